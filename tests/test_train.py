"""Training loop tests: loss goes down, exact resume, sweep == separate runs, clear errors.

Small synthetic datasets in the datagen format (objects resting flat on the tiny pool, no physics)
keep this fast; the real generator is exercised through the on-the-fly path with a stub factory.
"""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import pytest

from mjx_clutter import dataset as ds
from mjx_clutter.world import POOLS
from nets import train_data, training
from nets.dipn import DIPNConfig
from nets.train_presets import PRESETS, gn_debug_config
from nets.train_synthetic import grasp_fields, push_fields
from nets.training import Config, DataConfig, SweepConfig, TrainConfig, TrainError

POOL = [list(x) for x in POOLS["tiny"].slots]
NUM_SLOTS = sum(c for _, c in POOLS["tiny"].slots)


def _push_fields(n: int, seed: int = 0) -> dict:
    return push_fields(n, NUM_SLOTS, seed)


def _grasp_fields(n: int, seed: int = 0) -> dict:
    return grasp_fields(n, NUM_SLOTS, seed)


def write_dataset(folder, kind: str, fields: dict, shard: int = 8) -> str:
    import os

    os.makedirs(folder, exist_ok=True)
    n = len(next(iter(fields.values())))
    shards = [ds.write_shard(str(folder), i, {k: v[s:s + shard] for k, v in fields.items()})
              for i, s in enumerate(range(0, n, shard))]
    ds.write_json_atomic(os.path.join(folder, ds.MANIFEST), dict(
        format_version=ds.FORMAT_VERSION, kind=kind, config={}, pool=POOL, shards=shards, next_batch=0,
        next_position=0, dropped={}, complete=True))
    return str(folder)


@pytest.fixture(scope="module")
def push_data(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("push"), "push", _push_fields(12))


@pytest.fixture(scope="module")
def grasp_data(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("grasp"), "grasp", _grasp_fields(12))


def dipn_cfg(folder, out, name, **train_kw) -> Config:
    t = dict(steps=8, batch_size=4, chunk_steps=2, optimizer="adam", lr=3e-3, weight_decay=0.0, warmup_steps=0,
             schedule="constant", eval_every=8, checkpoint_every=2, eval_batch=4)
    t.update(train_kw)
    return Config(net="dipn", name=name, out_dir=str(out), dipn=DIPNConfig.small(),
                  data=DataConfig(folder=folder, holdout_fraction=0.34, eval_samples=4, prefetch_chunks=1),
                  train=TrainConfig(**t), progress=False, export=False)


def _flat(params):
    return np.concatenate([np.asarray(x).reshape(-1) for x in jax.tree.leaves(params)])


def test_dipn_loss_decreases_and_outputs(push_data, tmp_path):
    cfg = dipn_cfg(push_data, tmp_path, "a")
    res = training.train(cfg, log_fn=None)
    loss = res.losses[..., 0]  # [chunks, T]
    assert loss.shape == (4, 2)
    assert loss[-1].mean() < 0.8 * loss[0].mean(), loss
    run = tmp_path / "a"
    saved = json.loads((run / "config.json").read_text())
    assert training.config_from_json(saved["config"]) == cfg
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r["split"] == "train"] == [2, 4, 6, 8]
    ev = [r for r in rows if r["split"] == "eval"]
    assert len(ev) == 1 and "baseline_pos_err_mm" in ev[0] and ev[0]["variant"] == 0
    assert (run / "checkpoints" / "latest" / "meta.json").exists()
    assert (run / "checkpoints" / "best" / "meta.json").exists()
    params, cfg2 = training.load_run_params(run, "latest")
    np.testing.assert_array_equal(_flat(params), _flat(res.state.params))
    # the exported checkpoint, scored on the same held-out split, gives the run's last eval row
    from nets import score

    exported = training.export_run(run, tmp_path / "exp", which="latest")
    got = score.main([str(exported), "--data", push_data, "--holdout-fraction", "0.34", "--eval-samples", "4",
                      "--batch", "4", "--json", str(tmp_path / "score.json"),
                      "--figure", str(tmp_path / "fig.png"), "--figure-samples", "2", "--breakdown"])
    for k in ("pos_err_mm", "moved_within_both", "baseline_pos_err_mm", "num_objects"):
        assert got[k] == pytest.approx(res.eval_rows[0][k], rel=1e-5, abs=1e-6), k
    for by in ("turn", "move", "object"):  # each breakdown's bins share out the moved objects, and add up to the total
        rows = [r for r in got["breakdown"] if r["by"] == by]
        assert sum(r["count"] for r in rows) == got["num_moved"], rows
        both = sum(r["count"] * r["within_both"] for r in rows if r["count"])
        assert both == pytest.approx(got["moved_within_both"] * got["num_moved"], abs=1e-3), rows
    held = ds.Dataset(push_data).split(0.34, 0, "scene")[1][:4]  # the run's split: whole scenes
    assert json.loads((tmp_path / "score.json").read_text())["samples"] == len(held) >= 1
    from nets import checkpoint

    best = checkpoint.read_checkpoint_info(training.export_run(run, tmp_path / "best"))["metadata"]  # + eval row
    assert best["eval"]["pos_err_mm"] == pytest.approx(res.eval_rows[0]["pos_err_mm"], rel=1e-6)
    import cv2

    fig = cv2.imread(str(tmp_path / "fig.png"))
    assert fig is not None and fig.shape[0] > 100 and fig.shape[1] > 3 * 224  # before | after | predicted
    with pytest.raises(SystemExit, match="error:"):
        score.main([str(tmp_path / "exp"), "--data", str(tmp_path / "nope")])


def _mirrored(cfg: Config) -> Config:
    return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, mirror_augment=True))


def test_resume_is_exact(push_data, tmp_path):
    """With mirror augmentation on: its draws depend on the step alone, so they resume too."""
    full = training.train(_mirrored(dipn_cfg(push_data, tmp_path, "full")), log_fn=None)
    plain = training.train(dipn_cfg(push_data, tmp_path, "plain"), log_fn=None)
    assert not np.array_equal(full.losses, plain.losses)  # the mirrored pushes reached the loss
    cfg = _mirrored(dipn_cfg(push_data, tmp_path, "cut"))
    part = training.train(cfg, stop_at_step=4, log_fn=None)
    assert part.step == 4
    rest = training.train(cfg, log_fn=None)  # resumes from checkpoints/latest at step 4
    assert rest.step == 8 and rest.losses.shape[0] == 2
    np.testing.assert_array_equal(_flat(rest.state.params), _flat(full.state.params))
    np.testing.assert_array_equal(_flat(rest.state.opt_state), _flat(full.state.opt_state))
    np.testing.assert_array_equal(np.concatenate([part.losses, rest.losses]), full.losses)
    steps = [json.loads(x)["step"] for x in (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()
             if json.loads(x)["split"] == "train"]
    assert steps == [2, 4, 6, 8]  # no duplicated rows
    # a different config may not resume this run
    with pytest.raises(TrainError, match="different config.*lr"):
        training.train(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, lr=1e-3)), log_fn=None)


def test_mirror_draws_are_per_step_and_about_half():
    cfg = _mirrored(dipn_cfg("x", "runs", "m"))
    a, b = training.mirror_draws(cfg, 3, 4000), training.mirror_draws(cfg, 4, 4000)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(training.mirror_draws(cfg, 3, 4000)))
    assert not np.array_equal(np.asarray(a), np.asarray(b))
    assert 0.45 < float(np.mean(np.asarray(a))) < 0.55


def test_runs_saved_before_a_new_config_field_still_resume(tmp_path):
    cfg = dipn_cfg("data/push", tmp_path, "old")
    run = tmp_path / "old"
    (run / "checkpoints" / "latest").mkdir(parents=True)
    saved = {"format": training.RUN_FORMAT, "version": training.RUN_VERSION,
             "config": training._jsonable(training.config_to_json(cfg))}
    del saved["config"]["data"]["mirror_augment"]  # a run saved before the field existed
    (run / "config.json").write_text(json.dumps(saved))
    assert training._prepare_run_dir(cfg)[1]
    with pytest.raises(TrainError, match="data.mirror_augment: False -> True"):
        training._prepare_run_dir(_mirrored(cfg))
    # the GN section of a DIPN run plays no part: changing it still resumes
    assert training._prepare_run_dir(dataclasses.replace(cfg, gn=dataclasses.replace(cfg.gn, stem_features=8)))[1]


def test_sweep_matches_separate_runs(push_data, tmp_path):
    base = dipn_cfg(push_data, tmp_path, "sweep", steps=4, eval_every=4, checkpoint_every=4)
    sweep = training.train(dataclasses.replace(base, sweep=SweepConfig(seeds=(0, 1), lr=(3e-3,))), log_fn=None)
    assert len(sweep.variants) == 2
    for r, seed in enumerate((0, 1)):
        one = training.train(dataclasses.replace(base, name=f"s{seed}",
                                                 train=dataclasses.replace(base.train, seed=seed)), log_fn=None)
        np.testing.assert_allclose(_flat(training.unstack(sweep.state.params, r)),
                                   _flat(training.unstack(one.state.params, 0)), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(sweep.losses[..., r], one.losses[..., 0], rtol=1e-4, atol=1e-6)
        assert sweep.eval_rows[r]["pos_err_mm"] == pytest.approx(one.eval_rows[0]["pos_err_mm"], rel=1e-3, abs=1e-3)
    rows = [json.loads(x) for x in (tmp_path / "sweep" / "metrics.jsonl").read_text().splitlines()]
    assert {r["variant"] for r in rows} == {0, 1}


def test_step_loops_train_alike(push_data, tmp_path):
    """A chunk run as one lax.scan and as per-step calls (the CPU's default) train the same
    parameters, with mirror augmentation drawn per step in both."""
    base = _mirrored(dipn_cfg(push_data, tmp_path, "loop", steps=4, eval_every=4, checkpoint_every=4))
    runs = {loop: training.train(dataclasses.replace(base, name=loop, train=dataclasses.replace(
        base.train, step_loop=loop)), log_fn=None) for loop in ("scan", "python")}
    np.testing.assert_allclose(_flat(runs["scan"].state.params), _flat(runs["python"].state.params),
                               rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(runs["scan"].losses, runs["python"].losses, rtol=1e-4, atol=1e-6)
    assert runs["scan"].losses.size == 4  # 4 steps x 1 variant


def test_sweep_variants_product_and_zip():
    cfg = Config(sweep=SweepConfig(seeds=(0, 1, 2), lr=(1e-3, 3e-4)))
    v = training.sweep_variants(cfg)
    assert len(v) == 6 and {x["seed"] for x in v} == {0, 1, 2} and {x["lr"] for x in v} == {1e-3, 3e-4}
    z = training.sweep_variants(Config(sweep=SweepConfig(seeds=(0, 1), lr=(1e-3, 3e-4), zip=True)))
    assert [(x["seed"], x["lr"]) for x in z] == [(0, 1e-3), (1, 3e-4)]
    with pytest.raises(TrainError, match="zip"):
        training.sweep_variants(Config(sweep=SweepConfig(seeds=(0, 1, 2), lr=(1e-3, 3e-4), zip=True)))


def test_schedule_warmup_cosine():
    t = TrainConfig(steps=100, warmup_steps=10, warmup_factor=0.1, schedule="cosine", chunk_steps=10)
    f = [float(training.lr_factor(s, t)) for s in (0, 5, 10, 55, 100)]
    assert f[0] == pytest.approx(0.1) and f[1] == pytest.approx(0.55) and f[2] == pytest.approx(1.0)
    assert f[3] == pytest.approx(0.5, abs=1e-6) and f[4] == pytest.approx(0.0, abs=1e-6)


def test_gn_trains(grasp_data, tmp_path):
    cfg = Config(net="gn", name="gn", out_dir=str(tmp_path), gn=gn_debug_config(),
                 data=DataConfig(folder=grasp_data, holdout_fraction=0.34, eval_samples=4, prefetch_chunks=1),
                 train=TrainConfig(steps=6, batch_size=4, chunk_steps=3, optimizer="adam", lr=3e-3,
                                   weight_decay=0.0, schedule="constant", eval_every=6, checkpoint_every=6,
                                   eval_batch=4),
                 progress=False, export=True)
    res = training.train(cfg, log_fn=None)
    loss = res.losses[..., 0].reshape(-1)
    assert np.all(np.isfinite(loss)) and loss[-3:].mean() < loss[:3].mean()
    for k in ("accuracy", "auc", "baseline_accuracy", "baseline_loss"):
        assert k in res.eval_rows[0]
    from nets import checkpoint

    params, gcfg = checkpoint.restore_checkpoint(tmp_path / "gn" / "export" / "v0")
    assert gcfg == cfg.gn
    from nets import score  # the exported GN scored on the same split: the run's eval row and its reliability bins

    got = score.main([str(tmp_path / "gn" / "export" / "v0"), "--data", grasp_data, "--holdout-fraction", "0.34",
                      "--eval-samples", "4", "--batch", "4", "--breakdown"])
    assert got["accuracy"] == pytest.approx(res.eval_rows[0]["accuracy"], abs=1e-6)
    bins = got["breakdown"]
    assert sum(r["count"] for r in bins) == got["num"]
    succeeded = sum(r["count"] * r["success"] for r in bins if r["count"])
    assert succeeded == pytest.approx(got["positive_rate"] * got["num"])
    twin = score.main([str(tmp_path / "gn" / "export" / "v0"), "--data", grasp_data, "--holdout-fraction", "0.34",
                       "--eval-samples", "4", "--batch", "4", "--breakdown", "--twin-mean", "on"])
    total = lambda res: sum(r["count"] * r["mean_score"] for r in res["breakdown"] if r["count"])
    assert twin["num"] == got["num"] and total(twin) != pytest.approx(total(got), abs=1e-6)
    bf16 = score.main([str(tmp_path / "gn" / "export" / "v0"), "--data", grasp_data, "--holdout-fraction", "0.34",
                       "--eval-samples", "4", "--batch", "4", "--breakdown", "--dtype", "bfloat16"])
    # bf16 compute: the same samples, scores a rounding away from float32's (and not equal to them)
    assert bf16["num"] == got["num"] and total(bf16) != total(got)
    assert total(bf16) == pytest.approx(total(got), rel=0.05, abs=0.05)


def test_gn_reliability_bins_by_hand():
    from nets.score import gn_reliability

    rows = gn_reliability(np.array([-0.1, 0.2, 0.65, 0.69, 0.7, 1.3]), np.array([0, 0, 1, 0, 1, 1], bool))
    got = {r["bin"]: (r["count"], r["success"]) for r in rows if r["count"]}
    assert got == {"0.0-0.3": (2, 0.0), "0.6-0.7": (2, 0.5), "0.7-0.8": (1, 1.0), "0.9-1.0": (1, 1.0)}
    assert rows[-1]["mean_score"] == pytest.approx(1.3)


def test_score_sample_count_defaults():
    """--all scores every sample unless --eval-samples caps it; the held-out split defaults to 512."""
    from nets.score import HELD_OUT_SAMPLES, resolve_eval_samples

    assert resolve_eval_samples(None, all_samples=False) == HELD_OUT_SAMPLES == 512
    assert resolve_eval_samples(None, all_samples=True) >= 2**31 - 1
    assert resolve_eval_samples(4096, all_samples=True) == 4096
    assert resolve_eval_samples(7, all_samples=False) == 7
    with pytest.raises(ValueError, match="eval-samples"):
        resolve_eval_samples(0, all_samples=True)


@pytest.mark.parametrize("flags, message", [(["--holdout-fraction", "1.0"], "holdout-fraction"),
                                            (["--batch", "0"], "--batch"),
                                            (["--figure-samples", "0"], "figure-samples")])
def test_score_rejects_bad_flags_before_loading(flags, message, capsys):
    """nets.score checks its flags as train.py does, before it loads a checkpoint or reads the data."""
    from nets import score

    with pytest.raises(SystemExit) as e:
        score.main(["/nonexistent/checkpoint", "--data", "/nonexistent/data", *flags])
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_on_the_fly_stream_resumes_at_its_frontier(tmp_path):
    """The on-the-fly source with a stub generator: drops skipped, frontier restored exactly."""
    fields = _push_fields(40, seed=3)

    class Stub:
        def __init__(self, kind, gcfg):
            pass

        def __call__(self, b):
            off = 20 if b >= train_data.EVAL_BATCH_OFFSET else 0
            sl = slice(off + (b % 5) * 4, off + (b % 5) * 4 + 4)
            reasons = np.array([0, 1, 0, 0], np.int8)  # sample 1 of each batch is dropped
            return {k: v[sl] for k, v in fields.items()}, reasons

    cfg = Config(net="dipn", data=DataConfig(on_the_fly=True, eval_samples=5, gen_batch=4),
                 train=TrainConfig(batch_size=2, chunk_steps=2, steps=8, eval_every=8, checkpoint_every=8))
    a = train_data.OnTheFlySource(cfg, Stub)
    c0 = a.chunk(0, 2)
    pos = a.position(2)
    c1 = a.chunk(2, 2)
    b = train_data.OnTheFlySource(cfg, Stub)
    b.restore_position(pos)
    np.testing.assert_array_equal(b.chunk(2, 2)["pose_before"], c1["pose_before"])
    assert c0["pose_before"].shape == (2, 2, NUM_SLOTS, 3)
    np.testing.assert_array_equal(c0["pose_before"][0, 1], fields["pose_before"][2])  # 1 was dropped
    assert len(a.eval_data()["active"]) == 5


def test_on_the_fly_grasp_rate_is_read_up_to_a_step(tmp_path):
    """The GN baseline's training success rate: chunks fetched ahead do not count, and a resumed
    source continues from the saved totals (reproducible whatever the prefetch depth)."""
    class Stub:
        def __init__(self, kind, gcfg):
            pass

        def __call__(self, b):
            n = 4
            return ({"depth": np.zeros((n, 2, 2), np.float32), "seg": np.zeros((n, 2, 2), np.int8),
                     "colour": np.zeros((n, 2, 2, 3), np.uint8), "grasp_pixel": np.zeros((n, 2), np.int32),
                     "grasp_rotation": np.zeros(n, np.int32), "success": np.full(n, b % 2, np.float32)},
                    np.zeros(n, np.int8))

    cfg = Config(net="gn", data=DataConfig(on_the_fly=True, eval_samples=4, gen_batch=4),
                 train=TrainConfig(batch_size=2, chunk_steps=2, steps=8, eval_every=8, checkpoint_every=8))
    a = train_data.OnTheFlySource(cfg, Stub)
    a.chunk(0, 2)  # generator batch 0: 4 failures
    pos = a.position(2)
    a.chunk(2, 2)  # batch 1: 4 successes, fetched ahead
    assert a.train_positive_rate(2) == 0.0 and a.train_positive_rate(4) == 0.5
    b = train_data.OnTheFlySource(cfg, Stub)
    b.restore_position(pos)
    b.chunk(2, 2)
    assert b.train_positive_rate(4) == 0.5 and pos["samples"] == 4


def test_bad_dataset_and_checkpoint_errors(push_data, grasp_data, tmp_path):
    with pytest.raises(TrainError, match="does not exist.*datagen push"):
        training.train(dipn_cfg(str(tmp_path / "nope"), tmp_path, "x"), log_fn=None)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(TrainError, match="no manifest"):
        training.train(dipn_cfg(str(empty), tmp_path, "x"), log_fn=None)
    with pytest.raises(TrainError, match="holds 'grasp' samples"):
        training.train(dipn_cfg(grasp_data, tmp_path, "x"), log_fn=None)
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(push_data, broken)
    with open(broken / "shard-00000" / "pose_after.npy", "r+b") as f:
        f.truncate(100)
    with pytest.raises(TrainError, match="pose_after.npy.*truncated"):
        training.train(dipn_cfg(str(broken), tmp_path, "x"), log_fn=None)
    with pytest.raises(TrainError, match="multiple of --train.chunk-steps"):
        training.validate(dipn_cfg(push_data, tmp_path, "x", eval_every=3))
    with pytest.raises(TrainError, match="eval-folder"):  # flags that would be silently ignored
        training.validate(Config(data=DataConfig(on_the_fly=True, eval_folder=push_data)))
    with pytest.raises(TrainError, match="same copy"):
        training.validate(Config(data=DataConfig(folder=push_data), train=TrainConfig(init_from="x"),
                                 sweep=SweepConfig(seeds=(0, 1))))
    with pytest.raises(TrainError, match="DIPN only"):
        training.validate(Config(net="gn", data=DataConfig(folder=push_data, mirror_augment=True)))
    with pytest.raises(TrainError, match="--train.lr and --sweep.lr must be > 0"):
        training.validate(Config(data=DataConfig(folder=push_data), sweep=SweepConfig(lr=(1e-3, -1e-3))))
    with pytest.raises(TrainError, match="weight-decay"):
        training.validate(Config(data=DataConfig(folder=push_data), train=TrainConfig(weight_decay=-0.1)))
    with pytest.raises(TrainError, match="--data.eval-samples must be >= 1"):
        training.validate(Config(data=DataConfig(folder=push_data, eval_samples=0)))
    # corrupt / missing training checkpoints
    cfg = dipn_cfg(push_data, tmp_path, "ck")
    abstract = training.init_abstract_state(cfg, training.sweep_variants(cfg))
    with pytest.raises(TrainError, match="meta.json is missing"):
        training.load_train_checkpoint(tmp_path / "none", abstract)
    ck = tmp_path / "fake"
    ck.mkdir()
    (ck / "meta.json").write_text("{not json")
    with pytest.raises(TrainError, match="corrupt JSON"):
        training.load_train_checkpoint(ck, abstract)
    (ck / "meta.json").write_text(json.dumps(dict(format=training.RUN_FORMAT, version=training.RUN_VERSION)))
    with pytest.raises(TrainError, match="cannot be restored"):
        training.load_train_checkpoint(ck, abstract)


def test_cli_presets_and_overrides():
    import train

    cfg, name = train.parse(["--preset", "gn-debug", "--train.lr", "3e-4", "--data.folder", "data/grasp",
                             "--sweep.seeds", "0", "1", "--sweep.lr", "1e-3", "3e-4"])
    assert name == "gn-debug" and cfg.net == "gn" and cfg.train.lr == 3e-4
    assert cfg.data.folder == "data/grasp" and not cfg.data.on_the_fly
    assert len(training.sweep_variants(cfg)) == 4
    training.validate(cfg)
    for preset in PRESETS.values():
        training.validate(preset)
    with pytest.raises(SystemExit, match="unknown --preset"):
        train.parse(["--preset", "nope"])
    # generator settings beside a folder would be silently unused
    with pytest.raises(SystemExit, match=r"--data.engine, --data.gen-pool set the on-the-fly generator"):
        train.parse(["--preset", "dipn-debug", "--data.folder", "data/push", "--data.gen-pool", "vft-10",
                     "--data.engine", "mjx"])
    cfg, _ = train.parse(["--preset", "dipn-debug", "--data.gen_pool", "vft-10"])  # on the fly: used
    assert cfg.data.on_the_fly and cfg.data.gen_pool == "vft-10"


def test_weighted_dipn_loss_equals_dipn_loss():
    from mjx_clutter.world import make_world
    from nets import dipn

    fields = _push_fields(3, seed=5)
    world = make_world("tiny")
    cfg = Config(net="dipn", dipn=DIPNConfig.small())
    b = jax.jit(lambda f: training.prepare_batch(cfg, world, f))(fields)  # jitted: eager is slower
    params = dipn.init_dipn(jax.random.key(0), cfg.dipn)
    args = (params, b["obs"], b["active"], b["push"], b["target"])
    ref = jax.jit(lambda *a: dipn.dipn_loss(*a, config=cfg.dipn, beta=2.0))(*args)
    weighted = jax.jit(lambda wp, wr: training.dipn_weighted_loss(*args, wp, wr, config=cfg.dipn, beta=2.0))
    np.testing.assert_allclose(float(weighted(1.0, 1.0)), float(ref), rtol=1e-6)
    zero_rot = weighted(1.0, 0.0)
    assert float(zero_rot) < float(ref)


def test_extra_folders_read_together_and_split_as_alone(grasp_data, tmp_path):
    extra = _grasp_fields(10, seed=1)
    extra["policy"] = np.ones(10, np.int8)  # a field only this part has: left out of the union
    other = write_dataset(tmp_path / "extra", "grasp", extra)
    cfg = Config(net="gn", name="gn", out_dir=str(tmp_path), gn=gn_debug_config(),
                 data=DataConfig(folder=grasp_data, extra_folders=(other,), holdout_fraction=0.25, eval_samples=99),
                 train=TrainConfig(batch_size=4))
    src = train_data.FolderSource(cfg)
    assert len(src.ds) == 22 and "policy" not in src.ds.fields
    alone = [ds.Dataset(f).split(0.25, 0, "scene") for f in (grasp_data, other)]
    np.testing.assert_array_equal(src.eval_idx, np.concatenate([alone[0][1], alone[1][1] + 12]))
    np.testing.assert_array_equal(src.train_idx, np.concatenate([alone[0][0], alone[1][0] + 12]))
    got = src.ds.gather(np.array([13, 0]), ["grasp_rotation"])["grasp_rotation"]
    assert got[0] == extra["grasp_rotation"][1] and got[1] == ds.Dataset(grasp_data).gather([0])["grasp_rotation"][0]
    assert src.chunk(0, 2)["depth"].shape[:2] == (2, 4)
    wrong = write_dataset(tmp_path / "push", "push", _push_fields(8))
    with pytest.raises(TrainError, match="holds 'push'"):
        train_data.FolderSource(dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, extra_folders=(wrong,))))
    with pytest.raises(TrainError, match="extra-folders"):
        training.validate(dataclasses.replace(cfg, data=DataConfig(on_the_fly=True, extra_folders=(other,))))


def test_scene_split_holds_out_whole_scenes_the_same_after_a_remake(tmp_path):
    """DataConfig.split_by "scene": every push of one settled scene is on one side, and a folder
    remade from the same scenes with other drops and outcomes holds out the same scenes; the index
    split does neither (it holds out the same indices, whatever they now hold)."""
    base = _push_fields(30, seed=3)
    rep = {k: np.repeat(v, 3, axis=0) for k, v in base.items()}  # 3 pushes per settled scene
    key = ds.scene_keys(rep)
    assert len(np.unique(key)) == 30 and (key[0::3] == key[1::3]).all()
    first = write_dataset(tmp_path / "a", "push", rep)
    train, held = ds.Dataset(first).split(0.3, 0, "scene")
    assert len(held) and len(train) and set(key[held]).isdisjoint(key[train])
    assert 0.1 < len(held) / len(key) < 0.6
    # the remake: other samples dropped, other outcomes; the scene maker's colours are the same
    keep = np.setdiff1d(np.arange(90), [1, 4, 5, 17, 40, 41, 42, 60])
    remade = {k: v[keep] for k, v in rep.items()}
    remade["pose_after"] = remade["pose_after"] + np.float32(0.01)
    second = write_dataset(tmp_path / "b", "push", remade)
    key2 = key[keep]
    held2 = ds.Dataset(second).split(0.3, 0, "scene")[1]
    assert set(key2[held2]) == set(key[held]) & set(key2)
    held_i, held2_i = ds.Dataset(first).split(0.3, 0, "index")[1], ds.Dataset(second).split(0.3, 0, "index")[1]
    assert set(key2[held2_i]) != set(key[held_i]) & set(key2)
    # another seed, other scenes; a tiny folder still gets one scene on each side
    assert set(key[ds.Dataset(first).split(0.3, 1, "scene")[1]]) != set(key[held])
    two = write_dataset(tmp_path / "c", "push", {k: v[:6] for k, v in rep.items()})
    tr2, ho2 = ds.Dataset(two).split(0.01, 0, "scene")
    assert len(tr2) == len(ho2) == 3
    with pytest.raises(ValueError, match="split by"):
        ds.Dataset(first).split(0.3, 0, "scenes")
    with pytest.raises(ds.DatasetError, match="colour"):
        ds.scene_keys({"active": rep["active"]})


def test_runs_saved_before_the_scene_split_resume_and_score_by_index(push_data, tmp_path):
    """A saved config without data.split_by split by index: it loads as "index", resuming it under
    the new default is refused, and nets.score's --split-by auto reads the export's metadata."""
    from nets import checkpoint, score

    cfg = dipn_cfg(push_data, tmp_path, "old", steps=4, eval_every=2)
    saved = training.config_to_json(cfg)
    del saved["data"]["split_by"]
    assert training.config_from_json(saved).data.split_by == "index"
    cfg_index = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, split_by="index"))
    training.train(cfg_index, stop_at_step=2, log_fn=None)
    run = tmp_path / "old"
    info = json.loads((run / "config.json").read_text())
    del info["config"]["data"]["split_by"]
    (run / "config.json").write_text(json.dumps(info))
    with pytest.raises(TrainError, match="split_by"):
        training.train(dataclasses.replace(cfg, resume=True), log_fn=None)
    assert training.train(dataclasses.replace(cfg_index, resume=True), log_fn=None).step == 4
    exported = training.export_run(run, tmp_path / "exp", which="latest")
    assert checkpoint.read_checkpoint_info(exported)["metadata"]["data"]["split_by"] == "index"
    assert score.trained_split_by(str(exported)) == "index"
    params, net_cfg = checkpoint.restore_checkpoint(exported)
    bare = checkpoint.save_checkpoint(tmp_path / "bare", params, net_cfg, metadata={"step": 4})
    assert score.trained_split_by(str(bare)) == "index"  # an export that does not say: made before
    scene = checkpoint.save_checkpoint(tmp_path / "scene", params, net_cfg, metadata={"data": {"split_by": "scene"}})
    assert score.trained_split_by(str(scene)) == "scene"
    # fine-tuning an index-split export on a scene split is said; on the split it was trained with, not
    start = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, init_from=str(exported)))
    assert "split by index" in training.init_split_warning(start)
    assert training.init_split_warning(dataclasses.replace(start, data=cfg_index.data)) is None
    lines = []
    training.train(dataclasses.replace(start, name="tuned"), stop_at_step=2, log_fn=lines.append)
    assert any(ln.startswith("warning: --train.init-from") for ln in lines), lines


def test_export_of_a_run_without_checkpoints_says_so(tmp_path):
    (tmp_path / "run").mkdir()
    with pytest.raises(training.TrainError, match="no 'best' checkpoint yet"):
        training.export_run(tmp_path / "run", tmp_path / "out")
