"""Data-parallel training: the same result on 1 or 2 (faked CPU) devices and on 2 processes
(jax.distributed on one machine), resume across device counts, clear errors."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import numpy as np
import pytest
from test_train import _push_fields, dipn_cfg, write_dataset

from nets import training
from nets.parallel import ParallelConfig

JOB = os.path.join(os.path.dirname(__file__), "_parallel_train_job.py")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _env(devices: int) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT,
               XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    env.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(ROOT, ".jax_cache"))  # the jobs share compiles
    return env


def _job(data, out, name, devices, *extra, fake_devices=None, background=False):
    cmd = [sys.executable, JOB, str(data), str(out), name, str(devices), *map(str, extra)]
    env = _env(fake_devices or devices)
    if background:
        return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return r


def _load(out, tag):
    return np.load(out / f"{tag}-params.npy"), np.load(out / f"{tag}-losses.npy")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("push"), "push", _push_fields(12))


@pytest.fixture(scope="module")
def one_device(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    _job(data, out, "one", 1)
    return out, _load(out, "one-p0")


def test_two_devices_train_like_one(data, one_device):
    out, (p1, l1) = one_device
    r = _job(data, out, "two", 2)
    assert "devices 2" in r.stdout
    p2, l2 = _load(out, "two-p0")
    np.testing.assert_allclose(l2, l1, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(p2, p1, rtol=1e-3, atol=1e-5)


def test_resume_on_another_device_count(data, one_device):
    out, (p1, _) = one_device
    _job(data, out, "moved", 1, "--stop-at", 2, fake_devices=2)
    assert (out / "moved" / "checkpoints" / "latest").exists()
    _job(data, out, "moved", 2)  # same run, continued on two devices
    p, _ = _load(out, "moved-p0")
    np.testing.assert_allclose(p, p1, rtol=1e-3, atol=1e-5)


def test_two_processes_train_like_one(data, one_device):
    out, (p1, _) = one_device
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    extra = ["--coordinator", f"127.0.0.1:{port}", "--num-processes", 2]
    procs = [_job(data, out, "multi", 1, *extra, "--process-id", i, background=True) for i in range(2)]
    for p in procs:
        text, _ = p.communicate(timeout=600)
        assert p.returncode == 0, text[-3000:]
    for i in range(2):
        p, _ = _load(out, f"multi-p{i}")
        np.testing.assert_allclose(p, p1, rtol=1e-3, atol=1e-5)
    # only process 0 wrote the run folder's logs and checkpoints
    assert (out / "multi" / "checkpoints" / "latest" / "meta.json").exists()
    assert sum(1 for _ in open(out / "multi" / "metrics.jsonl")) > 0


def test_bad_device_counts_are_clear(data, tmp_path):
    cfg = dipn_cfg(data, tmp_path, "bad")
    with pytest.raises(training.TrainError, match="has 1 cpu device"):
        training.train(__import__("dataclasses").replace(cfg, parallel=ParallelConfig(devices=3)), log_fn=None)
    assert not (tmp_path / "bad").exists()
