"""Checkpoints: round trips and clear errors."""

import gc
import json
import shutil

import jax
import numpy as np
import pytest

from nets import checkpoint as ck
from nets.dipn import DIPNConfig, init_dipn
from nets.gn import GNConfig, init_gn

GN_CFG = GNConfig.tiny()
DIPN_CFG = DIPNConfig.small()


@pytest.fixture(scope="module")
def gn_params():
    return init_gn(jax.random.key(0, impl="rbg"), GN_CFG)


@pytest.fixture(scope="module")
def saved(tmp_path_factory, gn_params):
    path = tmp_path_factory.mktemp("ck") / "gn"
    ck.save_checkpoint(path, gn_params, GN_CFG, metadata={"step": 7})
    return path


def _equal(a, b):
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b))) and \
        jax.tree.structure(a) == jax.tree.structure(b)


def test_round_trip_gn(saved, gn_params):
    params, cfg = ck.restore_checkpoint(saved)
    assert cfg == GN_CFG and isinstance(cfg.stage_sizes, tuple)
    assert _equal(params, gn_params)
    params, _ = ck.restore_checkpoint(saved, expected_config=GN_CFG)
    assert ck.read_checkpoint_info(saved)["metadata"] == {"step": 7}


def test_round_trip_dipn(tmp_path):
    params = init_dipn(jax.random.key(1, impl="rbg"), DIPN_CFG)
    ck.save_checkpoint(tmp_path / "d", params, DIPN_CFG)
    restored, cfg = ck.restore_checkpoint(tmp_path / "d")
    assert cfg == DIPN_CFG and _equal(restored, params)


def test_refuses_to_overwrite_and_checks_what_it_saves(saved, gn_params, tmp_path):
    with pytest.raises(ck.CheckpointError, match="already holds"):
        ck.save_checkpoint(saved, gn_params, GN_CFG)
    with pytest.raises(ck.CheckpointError, match="does not match"):
        ck.save_checkpoint(tmp_path / "x", gn_params, GNConfig.tiny(fpn_features=8))
    shutil.copytree(saved, tmp_path / "y")
    ck.save_checkpoint(tmp_path / "y", gn_params, GN_CFG, overwrite=True, metadata={"step": 8})
    assert ck.read_checkpoint_info(tmp_path / "y")["metadata"] == {"step": 8}


def test_missing(tmp_path, saved):
    with pytest.raises(ck.CheckpointError, match="does not exist"):
        ck.restore_checkpoint(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ck.CheckpointError, match="config.json is missing"):
        ck.restore_checkpoint(tmp_path / "empty")
    shutil.copytree(saved, tmp_path / "noparams")
    shutil.rmtree(tmp_path / "noparams" / "params")
    with pytest.raises(ck.CheckpointError, match="params/ is missing"):
        ck.restore_checkpoint(tmp_path / "noparams")


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_corrupt(tmp_path, saved):
    bad = tmp_path / "json"
    shutil.copytree(saved, bad)
    (bad / "config.json").write_text("{not json")
    with pytest.raises(ck.CheckpointError, match="corrupt JSON"):
        ck.restore_checkpoint(bad)
    info = json.loads((saved / "config.json").read_text())
    info["config"]["no_such_field"] = 1
    (bad / "config.json").write_text(json.dumps(info))
    with pytest.raises(ck.CheckpointError, match="unknown GNConfig field"):
        ck.restore_checkpoint(bad)
    info = json.loads((saved / "config.json").read_text())
    info["format"] = "something-else"
    (bad / "config.json").write_text(json.dumps(info))
    with pytest.raises(ck.CheckpointError, match="not an mjx-clutter-nets checkpoint"):
        ck.restore_checkpoint(bad)
    # corrupt array data (metadata intact): zero a span of the largest data file
    arrays = tmp_path / "arrays"
    shutil.copytree(saved, arrays)
    big = max((f for f in (arrays / "params").rglob("*") if f.is_file() and "ocdbt.process" in str(f)),
              key=lambda f: f.stat().st_size)
    b = bytearray(big.read_bytes())
    b[len(b) // 4:len(b) // 2] = bytes(len(b) // 2 - len(b) // 4)
    big.write_bytes(bytes(b))
    with pytest.raises(ck.CheckpointError, match="could not read the parameter arrays"):
        ck.restore_checkpoint(arrays)
    # everything garbage
    for f in (arrays / "params").rglob("*"):
        if f.is_file():
            f.write_bytes(b"garbage")
    with pytest.raises(ck.CheckpointError, match="metadata"):
        ck.restore_checkpoint(arrays)
    gc.collect()  # orbax leaves coroutines of the failed read behind; collect them here


def test_mismatch(tmp_path, saved):
    with pytest.raises(ck.CheckpointError, match="fpn_features: stored 16 != expected 8"):
        ck.restore_checkpoint(saved, expected_config=GNConfig.tiny(fpn_features=8))
    with pytest.raises(ck.CheckpointError, match="holds a GNConfig, expected a DIPNConfig"):
        ck.restore_checkpoint(saved, expected_config=DIPN_CFG)
    # config.json edited to another architecture: the stored arrays no longer fit
    edited = tmp_path / "edited"
    shutil.copytree(saved, edited)
    info = json.loads((saved / "config.json").read_text())
    info["config"]["fpn_features"] = 8
    (edited / "config.json").write_text(json.dumps(info))
    with pytest.raises(ck.CheckpointError, match=r"shape .*fpn/inner0/bias: \(16,\) != expected \(8,\)"):
        ck.restore_checkpoint(edited)
