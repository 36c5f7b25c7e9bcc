"""Data generation: determinism, SIGKILL-resume, device-count independence, corruption, reader."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from mjx_clutter import datagen
from mjx_clutter import dataset as ds
from mjx_clutter.world import dataset_world

ARGS = ["--num-samples", "24", "--batch", "8", "--shard-size", "8", "--pool", "tiny", "--packed-max-objects", "4",
        "--engine", "cpu", "--no-progress"]


def small_cfg(out, **kw):
    base = dict(out=str(out), num_samples=24, batch=8, shard_size=8, pool="tiny", packed_max_objects=4,
                engine="cpu", progress=False)
    base.update(kw)
    return datagen.PushGenConfig(**base)


def checksums(folder):
    m = ds.read_manifest(folder)
    return [(e["count"], sorted((k, f["sha256"]) for k, f in e["files"].items())) for e in m["shards"]], m


def run_cli(out, extra_env=None, background=False):
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1",
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="1", JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    env.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.dirname(os.path.dirname(__file__)), ".jax_cache"))
    env.update(extra_env or {})
    cmd = [sys.executable, "-m", "mjx_clutter.datagen", "push", "--out", str(out)] + ARGS
    if background:
        return subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, timeout=600)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref")
    m = datagen.generate("push", small_cfg(out))
    return out, m


def test_reference_run_is_complete_and_counted(reference):
    out, m = reference
    assert m["complete"] and sum(s["count"] for s in m["shards"]) == 24 and len(m["shards"]) == 3
    data = ds.Dataset(str(out), verify_checksums=True)
    assert len(data) == 24
    s = data.gather(np.arange(24))
    o = s["active"].shape[1]
    assert s["pose_before"].shape == (24, o, 3) and s["qpos_before"].shape == (24, o, 7)
    moved = np.linalg.norm(s["pose_after"][..., :2] - s["pose_before"][..., :2], axis=-1)[s["active"]]
    assert (moved > 0.005).mean() > 0.2  # pushes hit objects
    assert np.isfinite(s["pose_after"]).all()
    assert sum(m["dropped"].values()) >= 0 and set(m["dropped"]) == set(datagen.PUSH_DROP_REASONS[1:])


def test_same_seed_same_bytes(reference, tmp_path):
    out, _ = reference
    datagen.generate("push", small_cfg(tmp_path / "again"))
    assert checksums(out)[0] == checksums(tmp_path / "again")[0]


def test_sigkill_then_rerun_loses_and_duplicates_nothing(reference, tmp_path):
    out, ref_manifest = reference
    target = tmp_path / "killed"
    proc = run_cli(target, background=True)
    deadline = time.time() + 300
    while time.time() < deadline:
        mp = target / "manifest.json"
        if mp.exists() and json.loads(mp.read_text())["shards"]:
            break
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    killed_mid_run = proc.poll() is None
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    partial = json.loads((target / "manifest.json").read_text())
    assert killed_mid_run and not partial["complete"], "the job finished before it could be killed"
    run_cli(target)
    got, m = checksums(target)
    assert got == checksums(out)[0]
    assert m["dropped"] == ref_manifest["dropped"]


def test_two_devices_make_the_same_data(reference, tmp_path):
    out, _ = reference
    run_cli(tmp_path / "two", {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"})
    assert checksums(tmp_path / "two")[0] == checksums(out)[0]


def test_corrupted_and_truncated_shards_are_named(reference, tmp_path):
    import shutil

    out, _ = reference
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    f = bad / "shard-00001" / "pose_after.npy"
    raw = bytearray(f.read_bytes())
    raw[-1] ^= 0xFF
    f.write_bytes(bytes(raw))
    with pytest.raises(ds.DatasetError, match="shard-00001/pose_after.npy: checksum mismatch"):
        ds.verify(str(bad))
    f.write_bytes(bytes(raw[:-8]))
    with pytest.raises(ds.DatasetError, match="shard-00001/pose_after.npy: .* bytes, the manifest says"):
        ds.Dataset(str(bad))


def test_unknown_pool_is_a_clear_error_and_writes_nothing(tmp_path):
    with pytest.raises(ValueError, match="unknown pool; known pools: vft, vft-10"):
        datagen.generate("push", small_cfg(tmp_path / "x", pool="nope"))
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("kind, change, message", [
    ("push", dict(num_samples=0), "--num-samples must be > 0"),
    ("push", dict(batch=0), "--batch must be > 0"),
    ("push", dict(shard_size=-1), "--shard-size must be > 0"),
    ("push", dict(random_scene_share=1.5), "--random-scene-share must lie in"),
    ("push", dict(packed_min_objects=5, packed_max_objects=2), "--packed-min-objects 5 and --packed-max-objects 2"),
    ("push", dict(push_length_m=0.0), "--push-length-m must be > 0"),
    ("push", dict(pushes_per_scene=3), "--pushes-per-scene must be >= 1 and divide --batch 64"),
    ("push", dict(pushes_per_scene=0), "--pushes-per-scene must be >= 1"),
    ("grasp", dict(min_objects=4, max_objects=3), "--min-objects 4 and --max-objects 3"),
    ("grasp", dict(packed_share=-0.1), "--packed-share must lie in"),
])
def test_settings_that_cannot_make_a_dataset_are_refused_before_any_work(tmp_path, kind, change, message):
    base = datagen.PushGenConfig if kind == "push" else datagen.GraspGenConfig
    cfg = dataclasses.replace(base(out=str(tmp_path / "x"), pool="tiny", engine="cpu"), **change)
    with pytest.raises(ValueError, match=message):
        datagen.generate(kind, cfg)
    assert not (tmp_path / "x").exists()


def test_pushes_per_scene_share_a_settled_scene(tmp_path):
    """--pushes-per-scene 2: each settled scene gives two samples, each with its own push."""
    m = datagen.generate("push", small_cfg(tmp_path / "pps", num_samples=16, pushes_per_scene=2))
    assert m["complete"] and m["config"]["pushes_per_scene"] == 2
    s = ds.Dataset(str(tmp_path / "pps")).gather(np.arange(16))
    groups = {}
    for i in range(16):
        groups.setdefault(s["qpos_before"][i].tobytes(), []).append(i)
    sizes = sorted(len(g) for g in groups.values())
    assert max(sizes) == 2 and sizes.count(2) >= 4  # pairs from one scene (a drop may leave one alone)
    for g in groups.values():
        if len(g) == 2:
            a, b = g
            assert b == a + 1  # the two pushes of a scene are consecutive samples
            push = lambda i: np.r_[s["push_start_xy_m"][i], s["push_angle_rad"][i]]
            assert not np.array_equal(push(a), push(b))
    # a dataset made one push per scene is not resumed with two
    with pytest.raises(ds.DatasetError, match="--pushes-per-scene: 2 on disk, 1 now"):
        datagen.generate("push", small_cfg(tmp_path / "pps", num_samples=32))


def test_resume_with_other_config_is_refused(reference):
    out, _ = reference
    with pytest.raises(ds.DatasetError, match="another config .--random-push-share: 0.1 on disk, 0.5 now"):
        datagen.generate("push", small_cfg(out, random_push_share=0.5, num_samples=48))
    from mjx_clutter.world import PhysicsConfig

    with pytest.raises(ds.DatasetError, match=r"--physics\.object-friction: 0\.5 on disk, 0\.3 now"):  # by field
        datagen.generate("push", small_cfg(out, physics=PhysicsConfig(object_friction=0.3), num_samples=48))
    assert json.load(open(os.path.join(out, "manifest.json")))["config"]["physics"]["object_friction"] == 0.5


def test_manifest_from_before_physics_was_a_field_resumes(reference, tmp_path):
    import shutil

    out = str(tmp_path / "old")
    shutil.copytree(reference[0], out)
    path = os.path.join(out, "manifest.json")
    manifest = json.load(open(path))
    del manifest["config"]["physics"]
    json.dump(manifest, open(path, "w"))
    # a dataset of that age was made without rolling friction (primitives.LEGACY_VALUES), the rest of
    # its physics at the defaults: it resumes with exactly that
    with pytest.raises(ds.DatasetError, match=r"--physics.rolling-friction-m: 0.0 on disk, 0.001 now"):
        datagen.generate("push", small_cfg(out))
    old = small_cfg(out)
    old = dataclasses.replace(old, physics=dataclasses.replace(old.physics, rolling_friction_m=0.0))
    assert datagen.generate("push", old)["complete"]
    # a physics field added later (at its default) does not block the resume either
    manifest = json.load(open(path))
    physics = json.load(open(os.path.join(reference[0], "manifest.json")))["config"]["physics"]
    manifest["config"]["physics"] = {k: v for k, v in physics.items() if k != "grasp_max_contact_points"}
    json.dump(manifest, open(path, "w"))
    assert datagen.generate("push", small_cfg(out))["complete"]


def test_reader_streams_shuffled_epochs(reference):
    out, _ = reference
    data = ds.Dataset(str(out))
    seen = [b["push_angle_rad"] for b in data.batches(6, seed=1, epochs=2, prefetch=2)]
    assert len(seen) == 8
    first, second = np.concatenate(seen[:4]), np.concatenate(seen[4:])
    allv = data.gather(np.arange(len(data)))["push_angle_rad"]
    np.testing.assert_array_equal(np.sort(first), np.sort(allv))  # each epoch covers every sample once
    assert not np.array_equal(first, second)
    train, hold = data.split(0.25)
    assert len(train) == 18 and len(hold) == 6 and not set(train) & set(hold)


def test_grasp_data(tmp_path):
    cfg = datagen.GraspGenConfig(out=str(tmp_path / "g"), num_samples=16, batch=8, shard_size=8, pool="tiny",
                                 max_objects=4, engine="cpu", progress=False)
    m = datagen.generate("grasp", cfg)
    s = ds.Dataset(cfg.out).gather(np.arange(16))
    assert s["depth"].shape == (16, 224, 224) and s["depth"].dtype == np.float16
    assert set(np.unique(s["success"])) <= {False, True}
    hit = s["seg"][np.arange(16), s["grasp_pixel"][:, 0], s["grasp_pixel"][:, 1]] > 0
    assert hit.mean() >= 0.5  # most grasps are aimed at objects
    assert (s["grasped_slot"][s["success"]] >= 0).all() and (s["grasped_slot"][~s["success"]] == -1).all()
    assert m["complete"] and "policy" not in s and "random_scene" not in s
    # nets.outcome_ceiling (grasp data): the recorded grasps, run again from the recorded poses at
    # rest (the settled scene's last velocities are not stored), mostly end as recorded; an action
    # rebuilt wrongly would agree about half the time
    from nets import outcome_ceiling

    res = outcome_ceiling.ceiling(cfg.out, samples=16, all_samples=True, conditions=(("replay", 0.0, 0.0),),
                                  batch=8, log=None)
    assert res["kind"] == "grasp" and res["samples"] == 16 and res["conditions"][0]["accuracy"] >= 14 / 16, res
    moved = outcome_ceiling.perturbed_grasps({k: s[k][:2] for k in ("grasp_pixel", "grasp_rotation", "grasp_z_m")},
                                             1.0, 22.5, np.array([0.0, np.pi / 2]), np.array([1.0, -1.0]))
    np.testing.assert_allclose(np.asarray(moved.xy_m) - outcome_ceiling.geometry.pixel_to_world(s["grasp_pixel"][:2]),
                               [[0.001, 0.0], [0.0, 0.001]], atol=1e-6)
    np.testing.assert_allclose(np.asarray(moved.angle_rad), (s["grasp_rotation"][:2] + [1, -1]) * np.pi / 8, atol=1e-6)
    check_strip_and_restore(cfg.out, tmp_path, s)
    # a dataset made before the packed / on-policy fields existed resumes (they were the defaults)
    path = os.path.join(cfg.out, "manifest.json")
    manifest = json.load(open(path))
    for k in ("packed_share", "packed_min_objects", "packed_max_objects", "policy_gn", "policy_share",
              "policy_greedy_share", "policy_q_min", "policy_power"):
        del manifest["config"][k]
    json.dump(manifest, open(path, "w"))
    assert datagen.generate("grasp", cfg)["complete"]
    with pytest.raises(ds.DatasetError, match=r"--packed-share: 0\.0 on disk, 0\.5 now"):
        datagen.generate("grasp", dataclasses.replace(cfg, packed_share=0.5, num_samples=32))
    # ... but one made before the fingers' closing ramp existed was made with them shut at once
    # (its manifest lacks the field), so it resumes only with --grasp-close-ramp-steps 0, and
    # replays with that physics
    manifest = json.load(open(path))
    del manifest["config"]["grasp_close_ramp_steps"]
    json.dump(manifest, open(path, "w"))
    with pytest.raises(ds.DatasetError, match=r"--grasp-close-ramp-steps: 0 on disk, 20 now"):
        datagen.generate("grasp", cfg)
    assert datagen.generate("grasp", dataclasses.replace(cfg, grasp_close_ramp_steps=0))["complete"]
    assert datagen.primitive_config(manifest["config"]).grasp_close_ramp_steps == 0
    assert datagen.primitive_config(cfg).grasp_close_ramp_steps == 20
    # likewise the settle's cap (60 steps) and the table's rolling friction (none) of every dataset made
    # before those fields: such a dataset resumes and replays only with its own physics
    manifest = json.load(open(path))
    del manifest["config"]["settle_max_steps"], manifest["config"]["physics"]["rolling_friction_m"]
    json.dump(manifest, open(path, "w"))
    old = dataclasses.replace(cfg, grasp_close_ramp_steps=0)
    with pytest.raises(ds.DatasetError, match=r"--physics.rolling-friction-m: 0.0 on disk, 0.001 now"):
        datagen.generate("grasp", dataclasses.replace(old, settle_max_steps=60))
    with pytest.raises(ds.DatasetError, match=r"--settle-max-steps: 60 on disk, 200 now"):
        datagen.generate("grasp", dataclasses.replace(old, physics=dataclasses.replace(old.physics,
                                                                                       rolling_friction_m=0.0)))
    assert datagen.primitive_config(manifest["config"]).settle_max_steps == 60
    assert dataset_world(manifest).physics.rolling_friction_m == 0.0


def test_grasps_per_scene_share_a_settled_scene(tmp_path):
    """--grasps-per-scene 2: each settled scene gives two grasp samples, each its own attempt."""
    cfg = datagen.GraspGenConfig(out=str(tmp_path / "gps"), num_samples=8, batch=8, shard_size=8, pool="tiny",
                                 max_objects=4, engine="cpu", progress=False, grasps_per_scene=2)
    assert datagen.generate("grasp", cfg)["complete"]
    s = ds.Dataset(cfg.out).gather(np.arange(8))
    groups = {}
    for i in range(8):
        groups.setdefault(s["depth"][i].tobytes(), []).append(i)
    sizes = sorted(len(g) for g in groups.values())
    assert max(sizes) == 2 and sizes.count(2) >= 3  # pairs from one scene (a physics drop may leave one alone)
    attempt = lambda i: np.r_[s["grasp_pixel"][i], s["grasp_rotation"][i]]
    for g in groups.values():
        if len(g) == 2:
            assert g[1] == g[0] + 1 and not np.array_equal(attempt(g[0]), attempt(g[1]))
    with pytest.raises(ValueError, match="--grasps-per-scene must be >= 1 and divide --batch 8"):
        datagen.generate("grasp", dataclasses.replace(cfg, out=str(tmp_path / "bad"), grasps_per_scene=3))


def check_strip_and_restore(folder, tmp_path, samples):
    """dataset_images: a grasp dataset without its images is small, refused by training and datagen
    with the way out named, and restores (also after an interruption) to the same samples."""
    from mjx_clutter import dataset_images as di
    from nets.train_config import TrainError
    from nets.train_data import open_dataset

    small, full = str(tmp_path / "small"), str(tmp_path / "full")
    assert di.main(["strip", folder, small]) == 0
    m = ds.verify(small)
    assert set(ds.Dataset(small).fields) == set(samples) - {"depth", "seg"}
    assert sum(f["bytes"] for e in m["shards"] for f in e["files"].values()) < 16 * 2000
    with pytest.raises(TrainError, match="dataset_images restore"):
        open_dataset(small, "gn")
    with pytest.raises(ds.DatasetError, match="cannot be extended"):
        datagen.generate("grasp", datagen.GraspGenConfig(out=small, num_samples=24, batch=8, shard_size=8,
                                                         pool="tiny", max_objects=4, engine="cpu", progress=False))
    with pytest.raises(ds.DatasetError, match="already stripped"):
        di.strip(small, str(tmp_path / "again"))
    with pytest.raises(ds.DatasetError, match="has its images already"):
        di.restore(folder, str(tmp_path / "again"))
    # a restore stopped after its first shard goes on from the second
    real_write, calls = ds.write_shard, []

    def stop_at_second(*a, **kw):
        calls.append(a[1])
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_write(*a, **kw)

    di.ds.write_shard = stop_at_second
    try:
        with pytest.raises(KeyboardInterrupt):
            di.restore(small, full, batch=3, progress=False)
    finally:
        di.ds.write_shard = real_write
    assert not os.path.exists(os.path.join(full, "manifest.json"))  # never read half-restored
    written = []
    di.ds.write_shard = lambda *a, **kw: written.append(a[1]) or real_write(*a, **kw)
    try:
        r = di.restore(small, full, batch=3, progress=False)
    finally:
        di.ds.write_shard = real_write
    assert written == [1] and r["images_restored"]["shards"] == 2
    got = ds.Dataset(full, verify_checksums=True).gather(np.arange(16))
    assert set(got) == set(samples)
    for k in samples:
        if k not in ("depth", "seg"):
            np.testing.assert_array_equal(got[k], samples[k], err_msg=k)
    # the same renderer: equal but for rays that graze an edge (at most a few pixels)
    assert (got["seg"] != samples["seg"]).sum() <= 4
    assert (got["depth"] != samples["depth"]).sum() <= 4
    assert r["images_restored"]["identical_shards"] >= 1
    with pytest.raises(ds.DatasetError, match="already holds a dataset"):
        di.restore(small, full)
    with pytest.raises(ds.DatasetError, match="cannot be extended"):
        datagen.generate("grasp", datagen.GraspGenConfig(out=full, num_samples=24, batch=8, shard_size=8,
                                                         pool="tiny", max_objects=4, engine="cpu", progress=False))
    # in parts: the second shard alone restores to the second half
    assert di.main(["strip", folder, str(tmp_path / "part"), "--shards", "1:"]) == 0
    part = di.restore(str(tmp_path / "part"), str(tmp_path / "part_full"), batch=8, progress=False)
    assert [e["name"] for e in part["shards"]] == ["shard-00001"] and not part["complete"]
    np.testing.assert_array_equal(ds.Dataset(str(tmp_path / "part_full")).gather(np.arange(8))["success"],
                                  samples["success"][8:])
    with pytest.raises(ds.DatasetError, match="no shards in 5:None"):
        di.strip(folder, str(tmp_path / "none"), shards=slice(5, None))
    check_restore_parts(folder, tmp_path, samples)


def check_restore_parts(folder, tmp_path, samples):
    """restore-parts: several stripped parts in one program without MuJoCo (blocked from import
    here, as on a GPU node given only the training wheels), cut by its time limit between shards
    and gone on with by the same command."""
    import subprocess
    import sys

    from mjx_clutter import dataset_images as di

    parts = [str(tmp_path / f"p{i}") for i in range(2)]
    for i, part in enumerate(parts):
        assert di.main(["strip", folder, part, "--shards", f"{i}:{i + 1}"]) == 0
    prefix = str(tmp_path / "grasp_")
    assert di.restore_parts(parts, prefix, batch=8, seconds=0, progress=False) == []  # cut before a shard
    block = tmp_path / "block"
    block.mkdir()
    for name in ("mujoco", "trimesh"):
        (block / f"{name}.py").write_text("raise ImportError('not on this node')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(block), os.getcwd()])}
    listed = tmp_path / "whole.txt"
    run = subprocess.run([sys.executable, "-m", "mjx_clutter.dataset_images", "restore-parts", *parts, "--into",
                          prefix, "--batch", "8", "--no-progress", "--list", str(listed)],
                         env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "2 of 2 parts restored whole" in run.stdout
    whole = listed.read_text().split()
    assert whole == [prefix + "p0", prefix + "p1"]
    got = np.concatenate([ds.Dataset(w).gather(np.arange(8))["success"] for w in whole])
    np.testing.assert_array_equal(got, samples["success"][:16])
    assert di.restore_parts(parts, prefix, progress=False) == whole  # already there: nothing rendered


def test_resume_differences_is_one_rule():
    """config_diff.resume_differences (datagen, train.py and evaluate.py resumes): free keys play no
    part, a field the saved config lacks counts as its default at any depth, the rest differ by name."""
    from mjx_clutter.config_diff import resume_differences

    defaults = dict(a=1, out="x", sub=dict(b=2, c=3), new=dict(d=4))
    saved = dict(a=1, out="old", sub=dict(b=2))
    assert resume_differences(saved, dict(defaults, out="y"), defaults, free=("out",)) == []
    assert resume_differences(saved, dict(defaults, sub=dict(b=2, c=5)), defaults, free=("out",)) == \
        [("sub.c", "3", "5")]
    assert resume_differences(saved, dict(a=1, sub=dict(b=2, c=3)), free=("out", "new")) == \
        [("sub.c", "(not set)", "3")]
    assert resume_differences(dict(saved, a=7), dict(defaults, out="old"), defaults) == [("a", "7", "1")]
    # legacy: a field the saved config lacks was made with its legacy value, where the config has it
    before_a = dict(out="old", sub=dict(b=2))
    assert resume_differences(before_a, defaults, defaults, free=("out",), legacy=dict(a=0)) == [("a", "0", "1")]
    assert resume_differences(before_a, dict(defaults, a=0), defaults, free=("out",), legacy=dict(a=0, gone=1)) == []


def test_policy_pick_greedy_and_rank_exploration():
    import jax
    import jax.numpy as jnp

    q = jnp.zeros((2, 3, 4)).at[1, 2, 3].set(1.5).at[0, 1, 1].set(0.9).at[1, 0, 0].set(0.3)
    cfg = datagen.GraspGenConfig(policy_greedy_share=1.0)
    greedy, i = datagen.policy_pick(cfg, jax.random.key(0), q)
    assert bool(greedy) and int(i) == 12 + 2 * 4 + 3
    cfg = datagen.GraspGenConfig(policy_greedy_share=0.0, policy_q_min=0.2, policy_power=1.5)
    picks = jax.vmap(lambda k: datagen.policy_pick(cfg, k, q))(jax.random.split(jax.random.key(1), 3000))
    assert not picks[0].any()
    counts = {int(v): int(c) for v, c in zip(*np.unique(np.asarray(picks[1]), return_counts=True))}
    assert set(counts) == {23, 5, 12}  # only the three grasps above 0.2
    # rank fractions u ~ power(1.5): P(rank 0) = (1/3)^1.5, P(rank 1) = (2/3)^1.5 - (1/3)^1.5
    np.testing.assert_allclose(counts[12] / 3000, (1 / 3) ** 1.5, atol=0.03)
    np.testing.assert_allclose(counts[5] / 3000, (2 / 3) ** 1.5 - (1 / 3) ** 1.5, atol=0.03)
    cfg = datagen.GraspGenConfig(policy_greedy_share=0.0, policy_q_min=2.0)  # none above: the argmax
    greedy, i = datagen.policy_pick(cfg, jax.random.key(2), q)
    assert bool(greedy) and int(i) == 23


def test_grasp_data_packed_and_on_policy(tmp_path):
    cfg = datagen.GraspGenConfig(out=str(tmp_path / "p"), num_samples=8, batch=8, shard_size=8, pool="tiny",
                                 max_objects=4, packed_share=0.5, packed_max_objects=4, policy_gn="gn",
                                 policy_share=1.0, policy_greedy_share=0.5, engine="cpu", progress=False)
    datagen.generate("grasp", cfg)
    s = ds.Dataset(cfg.out).gather(np.arange(8))
    assert set(np.unique(s["policy"])) <= {1, 2} and s["random_scene"].dtype == bool
    greedy = s["policy"] == 1
    np.testing.assert_array_equal(s["gn_q"][greedy], s["gn_q_max"][greedy])
    assert (s["gn_q"] <= s["gn_q_max"] + 1e-6).all()
    with pytest.raises(ValueError, match="not a GN"):
        datagen._policy_q_map_fn(dataclasses.replace(cfg, policy_gn="dipn"))


def test_multi_process_launch_and_merge(tmp_path):
    import socket

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    out = tmp_path / "multi"
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="1",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    env.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.dirname(os.path.dirname(__file__)), ".jax_cache"))
    procs = [
        subprocess.Popen([sys.executable, "-m", "mjx_clutter.datagen", "push", "--out", str(out)] + ARGS
                         + ["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                                                    "--process-id", str(i)],
                         env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        for i in range(2)
    ]
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err.decode()[-2000:]
    merged = datagen.main(["merge", str(out)])  # the CLI subcommand
    assert merged["complete"] and sum(s["count"] for s in merged["shards"]) == 24
    data = ds.Dataset(str(out), verify_checksums=True)
    assert len(data) == 24 and np.isfinite(data.gather(np.arange(24))["pose_after"]).all()


def test_push_ceiling_replays_the_recorded_pushes(reference):
    """nets.outcome_ceiling (push data): an unperturbed re-run reproduces the recorded outcomes, and the
    perturbations move the push where they say."""
    import math

    from nets import outcome_ceiling

    out, _ = reference
    res = outcome_ceiling.ceiling(str(out), samples=24, holdout_fraction=0.5,
                               conditions=(("replay", 0.0, 0.0), ("offset 3 mm", 3.0, 0.0)), batch=8, log=None)
    replay, shifted = res["conditions"]
    held = ds.Dataset(str(out)).split(0.5, 0, "scene")[1]  # the held-out scenes of train.py's split
    assert res["samples"] == len(held) >= 1 and replay["num_moved"] > 0
    assert replay["moved_within_both"] == 1.0 and replay["moved_pos_err_mm"] < 0.5, replay
    assert replay["num_moved"] == shifted["num_moved"]  # the population comes from the recorded outcomes
    raw = {"push_start_xy_m": np.array([[0.5, 0.0], [0.5, 0.1]]), "push_angle_rad": np.array([0.0, math.pi / 2]),
           "push_length_m": np.array([0.074, 0.074]), "push_z_m": np.array([0.01, 0.01])}
    moved = outcome_ceiling.perturbed_pushes(raw, 2.0, 1.0, np.array([1.0, -1.0]))
    np.testing.assert_allclose(np.asarray(moved.start_xy_m), [[0.5, 0.002], [0.502, 0.1]], atol=1e-6)
    np.testing.assert_allclose(np.asarray(moved.angle_rad), [math.radians(1.0), math.pi / 2 - math.radians(1.0)],
                               atol=1e-6)


def test_view_data_grid_draws_every_sample(reference, tmp_path):
    """`python -m mjx_clutter.view_data`: one tile per sample, laid out by column, saved as an image."""
    import cv2

    from mjx_clutter import view_data

    out = str(tmp_path / "push.png")
    canvas = view_data.grid(view_data.ViewConfig(folder=str(reference[0]), num=5, columns=2, out=out))
    # push tiles are before | after side by side (224 + 2 + 224 px), 2 columns x 3 rows, 4 px gaps
    assert canvas.shape == (3 * (224 + 4), 2 * (450 + 4), 3)
    assert cv2.imread(out).shape == canvas.shape
    assert (canvas[:224, :450] != 40).any(axis=-1).mean() > 0.5  # a drawn tile, not the empty canvas
    assert (canvas[2 * 228 :, 454:] == 40).all()  # the sixth cell stays empty
