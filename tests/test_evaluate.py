"""evaluate.py end to end on a tiny pool (C engine, stub nets, 2 runs, 3-action cap), sweeps, errors,
and the physics-oracle transition (MJX) on a tiny case."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import place

from mjx_clutter import scenes
from search import episode_runner, evaluation
from search.episode_metrics import METRIC_KEYS, TerminationConfig
from search.evaluation import EvalConfig, SweepConfig, evaluate

FAST = dict(pool="tiny", nets="stub", stub_rotations=4, runs=2, num_candidates=4, iterations=2, max_depth=2,
            rollout="none", engine="cpu", termination=TerminationConfig(max_actions=3), quiet=True)


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory, tiny_world):
    d = tmp_path_factory.mktemp("cases")
    a = place(tiny_world, [("vft/cube", 0.50, 0.00, 0.0), ("vft/cube", 0.56, 0.0, 0.0),
                           ("vft/rect", 0.50, 0.07, 0.3)], target=0)
    b = place(tiny_world, [("vft/cylinder", 0.45, -0.05, 0.0), ("vft/cube", 0.60, 0.08, 0.5)], target=0)
    scenes.write_scene_file(str(d / "a.txt"), tiny_world, a)
    scenes.write_scene_file(str(d / "b.txt"), tiny_world, b)
    return str(d)


def test_end_to_end_results_json(scene_dir, tmp_path):
    out = str(tmp_path / "run")
    res = evaluate(EvalConfig(scenes=scene_dir, out=out, planner="vft", **FAST))
    with open(os.path.join(out, "results.json")) as f:
        js = json.load(f)
    assert js["task"] == "retrieval" and set(js["cases"]) == {"a", "b"}
    assert js["grasp_removal"] == "lifted" == js["config"]["grasp_removal"]
    for m in list(js["cases"].values()) + [js["total"]]:
        assert set(METRIC_KEYS) <= set(m)
        assert 0.0 <= m["completion"] <= 1.0 and m["planning_s_per_decision"] > 0
    assert len(js["episodes"]) == 4 and all(1 <= e["actions"] <= 3 for e in js["episodes"])
    assert all(e["end_reason"] in ("success", "cap", "target_lost", "physics_error") for e in js["episodes"])
    for e in js["episodes"]:  # every successful grasp takes one object off the table; the rest are counted
        assert e["left_in_workspace"] + e["left_outside_workspace"] == e["num_objects"] - e["grasp_successes"], e
        assert len(e["left_workspace_after"]) >= e["left_outside_workspace"], e  # the scenes start inside
        log = e["log"]  # one record per action, agreeing with the episode's counts
        assert len(log) == e["actions"] and sum(s["kind"] == "push" for s in log) == e["pushes"], e
        assert sum(bool(s["success"]) for s in log if s["kind"] == "grasp") == e["grasp_successes"], e
        assert all(0.0 <= s["q"] <= 1.5 for s in log), e
        # VFT pushes only after searching (the root Q under its threshold), and every searched push has a value
        assert all(s["value"] is not None and s["q"] <= 0.8 for s in log if s["kind"] == "push"), e
        assert all(s["imagined_q"] is not None for s in log if s["kind"] == "push"), e
        assert all(s["value"] is None and s["success"] is not None for s in log if s["kind"] == "grasp"), e
    assert os.path.isfile(os.path.join(out, "results.md"))
    assert os.path.isfile(os.path.join(out, "strips", "a.png"))
    assert os.path.getsize(os.path.join(out, "videos", "b.mp4")) > 0
    assert res["total"]["trials"] == 4
    # a VFT push panel carries the imagined outcomes of the root's best children beside it
    side = 448 + 448 // 3
    for e in (e for e in js["episodes"] if e["run"] == 0):
        h, w = cv2.imread(os.path.join(out, "strips", f"{e['case']}.png")).shape[:2]
        assert h == 448 and w == (side if e["pushes"] else 448) * (e["actions"] + 1), (e, w)
    assert any(e["pushes"] for e in js["episodes"] if e["run"] == 0)
    for e in (e for e in js["episodes"] if e["run"] == 0):  # one search tree per searched decision
        assert os.path.isfile(os.path.join(out, "trees", f"{e['case']}.png")) == (e["pushes"] > 0)


def test_sweep_is_one_program_with_two_rows(scene_dir, tmp_path, monkeypatch):
    calls = []
    real = evaluation.run_batch

    def spy(*a, **kw):
        calls.append(a[8])  # num_grid
        return real(*a, **kw)

    monkeypatch.setattr(evaluation, "run_batch", spy)
    cfg = EvalConfig(scenes=os.path.join(scene_dir, "a.txt"), out=str(tmp_path / "sw"), planner="one-step",
                     strips=False, videos=False, sweep=SweepConfig(grasp_q_threshold=(0.3, 2.0)), **FAST)
    res = evaluate(cfg)
    assert calls == [2]  # one batched program over both grid points
    assert len(res["sweep"]) == 2
    assert [r["params"]["grasp_q_threshold"] for r in res["sweep"]] == [0.3, 2.0]
    # threshold 2.0 can never be met by the stub's Q <= 1: every first action is a push
    first = [r["total"]["end_reasons"] for r in res["sweep"]]
    assert all(sum(f.values()) == 2 for f in first)
    # the grid points are episodes of one batch: each plays out as it does alone
    alone = evaluate(dataclasses.replace(cfg, out=str(tmp_path / "alone"), sweep=SweepConfig(grasp_q_threshold=(2.0,))))
    strip = lambda e: {k: v for k, v in e.items() if k not in ("plan_s", "grid")}  # noqa: E731
    assert [strip(e) for e in res["episodes"] if e["grid"] == 1] == [strip(e) for e in alone["episodes"]]


def test_push_streak_limit_turns_the_next_push_into_a_grasp(scene_dir, tmp_path):
    """With a grasp threshold the stub's Q never meets, the one-step planner pushes every step;
    --push-streak-limit 1 makes every second action the planner's best grasp."""
    kinds = {}
    for limit in (0, 1):
        res = evaluate(EvalConfig(scenes=os.path.join(scene_dir, "a.txt"), out=str(tmp_path / f"l{limit}"),
                                  planner="one-step", strips=False, videos=False, push_streak_limit=limit,
                                  sweep=SweepConfig(grasp_q_threshold=(2.0,)), **FAST))
        kinds[limit] = [(e["actions"], e["pushes"]) for e in res["episodes"]]
    assert all(p == a for a, p in kinds[0]), kinds  # no limit: pushes only
    assert all(p == (a + 1) // 2 for a, p in kinds[1]), kinds  # push, grasp, push, ...
    with pytest.raises(ValueError, match="--push-streak-limit"):
        evaluate(EvalConfig(scenes=os.path.join(scene_dir, "a.txt"), out=str(tmp_path / "bad"), planner="one-step",
                            strips=False, videos=False, push_streak_limit=-2, **FAST))
    assert evaluation.resolve_push_streak_limit(-1, "removal") == 1
    with pytest.raises(ValueError, match=r"--grasp-close-ramp-steps must lie in \[0, 50\]"):
        evaluate(EvalConfig(scenes=os.path.join(scene_dir, "a.txt"), out=str(tmp_path / "bad"), planner="one-step",
                            strips=False, videos=False, grasp_close_ramp_steps=51, **FAST))
    assert evaluation.resolve_push_streak_limit(-1, "retrieval") == 0


def test_planning_in_chunks_matches_vmap(scene_dir, tmp_path):
    """--plan-batch 1 (lax.map, the CPU path) decides exactly as the vmapped batch."""
    eps = []
    for pb in (0, 1):
        res = evaluate(EvalConfig(scenes=os.path.join(scene_dir, "a.txt"), out=str(tmp_path / f"pb{pb}"),
                                  planner="vft", plan_batch=pb, strips=False, videos=False, **FAST))
        eps.append([{k: v for k, v in e.items() if k != "plan_s"} for e in res["episodes"]])
    assert eps[0] == eps[1]


def test_an_episode_renders_in_a_batch_as_it_does_alone(tiny_world):
    """On a CPU the runner renders episode by episode (``per_episode``), so an episode resumed alone
    sees the depth maps it saw in the full batch, bit for bit (a vmapped render of these tilted
    objects differs by up to 4e-7 m between a batch of 10 and of 1 on the 2-core CPU)."""
    from mjx_clutter import render
    from mjx_clutter.state import scene_to_state

    n = 10
    scene = place(tiny_world, [("vft/cube", 0.50, 0.00, 0.0), ("vft/rect", 0.56, 0.0, 0.0),
                               ("vft/cylinder", 0.50, 0.07, 0.3)], target=0)
    state = jax.vmap(lambda s: scene_to_state(tiny_world, s))(jax.tree.map(lambda x: jnp.stack([x] * n), scene))
    o, rng = state.num_slots, np.random.default_rng(0)
    q = np.array(state.qpos)
    slots = q[:, : 7 * o].reshape(n, o, 7)
    slots[..., :2] += rng.uniform(-0.03, 0.03, (n, o, 2))
    slots[..., 2] += 0.02
    quat = rng.normal(size=(n, o, 4))
    slots[..., 3:] = quat / np.linalg.norm(quat, axis=-1, keepdims=True)
    q[:, : 7 * o] = slots.reshape(n, -1)
    state = dataclasses.replace(state, qpos=jnp.asarray(q, jnp.float32))
    observe = episode_runner.per_episode(lambda s: render.observe(tiny_world, s))
    batch = observe(state)
    for i in range(n):
        alone = observe(jax.tree.map(lambda x: x[i : i + 1], state))
        for a, b in zip(jax.tree.leaves(alone), jax.tree.leaves(batch)):
            np.testing.assert_array_equal(np.asarray(a[0]), np.asarray(b[i]))


def test_tail_chunks_decide_as_the_full_chunk(scene_dir, tmp_path, monkeypatch):
    """--tail-chunks (the default): once half of a chunk of 4 episodes has ended (halving here, a
    quarter by default), the rest are planned in a chunk of 2, and every episode plays out as with
    the full chunk throughout (--no-tail-chunks). Ahead (an accelerator's way, forced here), the
    chunk of 2 compiles in a background thread from the first step and is used once ready."""
    from search import plan_memory

    monkeypatch.setattr(plan_memory, "TAIL_FACTOR", 2)
    used, background = [], []
    real_get, real_finish = plan_memory.TailChunks.get, plan_memory.TailChunks.finish
    monkeypatch.setattr(plan_memory.TailChunks, "get",
                        lambda self, *a: used.append(real_get(self, *a)[0]) or real_get(self, *a))
    monkeypatch.setattr(plan_memory.TailChunks, "finish",
                        lambda self, wait: real_finish(self, wait) or background.append(dict(self.background_s)))
    eps = {}
    for mode in ("off", "when wanted", "ahead"):
        monkeypatch.setattr(episode_runner, "compile_tails_ahead", lambda: mode == "ahead")
        used.clear()
        res = evaluate(EvalConfig(scenes=scene_dir, out=str(tmp_path / mode), planner="vft", plan_batch=4,
                                  tail_chunks=mode != "off", strips=False, videos=False,
                                  **{**FAST, "termination": TerminationConfig(max_actions=4)}))
        eps[mode] = [{k: v for k, v in e.items() if k != "plan_s"} for e in res["episodes"]]
        assert eps[mode] == eps["off"], mode
        if mode == "when wanted":
            assert used[0] == 4 and 2 in used and background[-1] == {}, used  # the tail ran in a chunk of 2
        if mode == "ahead":  # 2 compiled in the background, whether or not in time (1 only if begun before the end)
            assert used[0] == 4 and 2 in background[-1] and set(background[-1]) <= {2, 1}, background


def test_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="not a scene set"):
        evaluation.load_cases(EvalConfig(scenes="vft-nope"))
    bad = tmp_path / "bad.txt"
    bad.write_text("vft/cube 1 1\n")
    with pytest.raises(ValueError, match=r"bad\.txt:1: expected 10 columns") as err:
        evaluation.load_cases(EvalConfig(scenes=str(bad)))
    assert "no pool fits" not in str(err.value)  # a malformed file is the file's fault, whatever the pool
    for change, flag in ((dict(runs=0), "--runs"), (dict(num_candidates=0), "--num-candidates"),
                         (dict(cases=-1), "--cases"), (dict(plan_batch=-2), "--plan-batch"),
                         (dict(sweep=evaluation.SweepConfig(iterations=(8, 0))), "--sweep.iterations")):
        with pytest.raises(ValueError, match=flag):
            evaluation.evaluate(dataclasses.replace(EvalConfig(out=str(tmp_path / "never")), **change))
    assert not (tmp_path / "never").exists()
    with pytest.raises(ValueError, match="--weights"):
        evaluation.resolve_weights(str(tmp_path / "missing"))
    with pytest.raises(ValueError, match="--weights"):
        evaluation.resolve_weights(str(tmp_path))  # exists but holds no checkpoint
    with pytest.raises(ValueError, match="needs a target"):
        evaluation.resolve_planner("vft", "removal")
    with pytest.raises(ValueError, match="--empty-jaws-m"):
        evaluation.load_nets(EvalConfig(empty_jaws_m=-0.01), None, "removal")


@pytest.fixture
def net_configs(monkeypatch):
    """{"gn": GNConfig, "dipn": DIPNConfig} that load_nets last handed to make_net_fns."""
    import search.models as models

    seen, orig = {}, models.make_net_fns

    def spy(gn_cfg, dipn_cfg, **kw):
        seen.update(gn=gn_cfg, dipn=dipn_cfg)
        return orig(gn_cfg, dipn_cfg, **kw)

    monkeypatch.setattr(models, "make_net_fns", spy)
    return seen


def test_gn_twin_mean_flag_reaches_the_gn_config(net_configs):
    """--gn-twin-mean on|off overrides the checkpoint's GNConfig.twin_mean; recorded in the nets
    description only when on (so results written before the option still resume)."""
    for setting, want in (("auto", False), ("on", True), ("off", False)):
        _, _, desc = evaluation.load_nets(EvalConfig(gn_twin_mean=setting), None, "removal")
        assert net_configs["gn"].twin_mean is want and desc.get("gn_twin_mean", False) is want


def test_nets_dtype_reaches_both_nets(net_configs):
    """--nets-dtype bfloat16 sets both nets' compute dtype (recorded in the nets description);
    the default float32 leaves the description as before the option."""
    for dtype in ("float32", "bfloat16"):
        _, _, desc = evaluation.load_nets(EvalConfig(nets_dtype=dtype), None, "removal")
        assert (net_configs["gn"].dtype, net_configs["dipn"].dtype) == (dtype, dtype)
        assert desc.get("nets_dtype", "float32") == dtype and ("nets_dtype" in desc) is (dtype != "float32")


def test_grid_helpers():
    pts = evaluation.traced_grid(SweepConfig(search_c=(1.0, 2.0, 4.0), discount=(0.6, 0.8)))
    assert len(pts) == 6 and pts[0] == dict(search_c=1.0, discount=0.6)
    hp = evaluation.stack_hparams(evaluation.base_hparams("vft"), pts)
    assert hp.search.c_uct.shape == (6,) and float(hp.search.discount[1]) == pytest.approx(0.8)
    assert hp.grasp_q_threshold.shape == (6,)
    assert evaluation.static_grid(SweepConfig(planner=("vft", "one-step"), iterations=(5,))) == [
        dict(planner="vft", iterations=5), dict(planner="one-step", iterations=5)]


def test_jitter_is_small(tiny_world):
    sc = place(tiny_world, [("vft/cube", 0.5, 0.0, 0.0), ("vft/rect", 0.6, 0.05, 0.4)])
    j = episode_runner.jitter_scene(jax.random.key(3), sc, 0.001, np.radians(1.0))
    d = np.linalg.norm(np.asarray(j.pos_m - sc.pos_m)[:, :2], axis=-1)
    assert np.all(d <= 0.001 + 1e-7) and d[np.asarray(sc.active)].max() > 0
    from mjx_clutter.geometry import yaw_from_quat

    dyaw = np.asarray(yaw_from_quat(j.quat) - yaw_from_quat(sc.quat))
    assert np.all(np.abs(dyaw) <= np.radians(1.0) + 1e-6)


@pytest.mark.skipif(not os.environ.get("MJX_CLUTTER_SLOW_TESTS"),
                    reason="MJX push compile (~1-3 min on 2 CPU cores); set MJX_CLUTTER_SLOW_TESTS=1")
def test_oracle_transition_moves_the_pushed_object(tiny_world):
    from mjx_clutter.state import scene_to_state
    from mjx_clutter.types import PushAction
    from search.episode_oracle import OracleParams, apply_deltas, make_sim_transition
    from search.planners import PoseDeltaState

    sc = place(tiny_world, [("vft/cube", 0.50, 0.0, 0.0), ("vft/cube", 0.50, 0.15, 0.0)])
    root = scene_to_state(tiny_world, sc)
    o = tiny_world.num_slots
    d = jnp.zeros((o, 3)).at[0, 0].set(0.01)  # the node: cube 0 already 1 cm further along +x
    moved = apply_deltas(root, d)
    assert float(moved.poses()[0, 0] - root.poses()[0, 0]) == pytest.approx(0.01, abs=1e-6)
    # push 0: along +x into cube 0 (from 6 cm behind its node position); push 1: in empty space
    pushes = PushAction.make(jnp.array([[0.45, 0.0], [0.35, -0.15]]), jnp.array([0.0, 0.0]))
    trans = jax.jit(make_sim_transition(tiny_world))
    child = trans(OracleParams(nets=None, root=root), jax.random.key(0), PoseDeltaState(d, root.active), pushes)
    dx = np.asarray(child.delta[:, :, 0])
    assert dx[0, 0] > 0.02  # pushed several cm beyond the node's 1 cm
    assert abs(dx[1, 0] - 0.01) < 0.003 and np.abs(dx[:, 1]).max() < 0.003  # nothing else moves


@pytest.mark.skipif(not os.environ.get("MJX_CLUTTER_SLOW_TESTS"),
                    reason="MJX push compile inside the planner (minutes on 2 CPU cores); set MJX_CLUTTER_SLOW_TESTS=1")
def test_oracle_planner_with_grasp_memory_end_to_end(scene_dir, tmp_path):
    """evaluate.py with the physics-oracle VFT (MJX transition per child) and the failed-grasp
    memory on: the planner takes MemoryParams around OracleParams, episodes finish, pictures land."""
    out = str(tmp_path / "oracle")
    res = evaluate(EvalConfig(scenes=os.path.join(scene_dir, "a.txt"), out=out, planner="vft-oracle", videos=False,
                              **{**FAST, "runs": 1}))
    assert res["total"]["trials"] == 1
    (ep,) = res["episodes"]
    assert 1 <= ep["actions"] <= 3 and ep["end_reason"] in ("success", "cap", "target_lost")
    assert os.path.isfile(os.path.join(out, "strips", "a.png"))
    assert os.path.isfile(os.path.join(out, "trees", "a.png")) == (ep["pushes"] > 0)


def test_random_drops_rest_inside_the_workspace(tiny_world):
    """drop_one_by_one: every object of two random drops rests inside the workspace, on the table;
    a scene settles the same alone as beside another; with a margin no object can meet, all are
    taken off the table (parked, inactive)."""
    from mjx_clutter import geometry
    from mjx_clutter.state import scene_to_state

    n = int(tiny_world.num_slots)
    drops = [scenes.random_drop_scene(jax.random.key(i), tiny_world, n) for i in range(2)]
    state = jax.vmap(lambda sc: scene_to_state(tiny_world, sc))(jax.tree.map(lambda *x: jnp.stack(x), *drops))
    state = jax.tree.map(np.asarray, state)
    engine = episode_runner.make_engine("cpu", tiny_world)
    rngs = lambda: [np.random.default_rng([0, i]) for i in range(2)]
    st = episode_runner.drop_one_by_one(tiny_world, engine, state, rngs(), final_rounds=1)
    alone = episode_runner.drop_one_by_one(tiny_world, engine, jax.tree.map(lambda x: x[1:], state), rngs()[1:],
                                           final_rounds=1)
    for a, b in zip(jax.tree.leaves(alone), jax.tree.leaves(jax.tree.map(lambda x: x[1:], st))):
        np.testing.assert_array_equal(a, b)
    q, active = np.asarray(st.slot_qpos()), np.asarray(st.active)
    assert active.sum() == 2 * n and np.all(np.asarray(st.ok))
    assert np.all(np.asarray(geometry.in_workspace(q[..., :2], 0.02)))
    assert np.all(q[..., 2] < 0.2) and np.all(q[..., 2] > 0.0)  # resting on the table or the pile
    gone = episode_runner.drop_one_by_one(tiny_world, engine, state, rngs(), margin_m=0.5, redrops=1, final_rounds=0)
    with pytest.raises(ValueError, match="1 generators for 2 scenes"):
        episode_runner.drop_one_by_one(tiny_world, engine, state, rngs()[:1])
    assert not np.asarray(gone.active).any()
    np.testing.assert_allclose(np.asarray(gone.slot_qpos())[..., :3],
                               np.broadcast_to(tiny_world.park_pos, (2, n, 3)), atol=1e-6)


def test_a_single_checkpoint_keeps_the_shipped_other_net():
    from nets import weights

    gn_dir = str(weights.path_of(weights.DEFAULTS["gn"]))
    dirs = evaluation.resolve_weights(gn_dir)
    assert dirs["gn"] == gn_dir
    assert dirs["dipn"] == str(weights.path_of(weights.DEFAULTS["dipn"]))


def test_an_interrupted_run_writes_the_episodes_that_had_ended(scene_dir, tmp_path, monkeypatch):
    """Ctrl-C in the second step's physics: results.json is written, its metrics are over the
    episodes that had ended after step 1, and those are the same episodes as in a full run."""
    cfg = dict(planner="one-step", strips=False, videos=False, **FAST)
    full = evaluate(EvalConfig(scenes=scene_dir, out=str(tmp_path / "full"), **cfg))["episodes"]
    real, calls = episode_runner.execute, []

    def interrupt_second(*a, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*a, **kw)

    monkeypatch.setattr(episode_runner, "execute", interrupt_second)
    out = str(tmp_path / "cut")
    res = evaluate(EvalConfig(scenes=scene_dir, out=out, **cfg))
    with open(os.path.join(out, "results.json")) as f:
        js = json.load(f)
    ended = [e for e in js["episodes"] if e["end_reason"] != "running"]
    assert js["interrupted"]["at_step"] == 2 and js["interrupted"]["episodes"] == 4
    assert js["interrupted"]["ended"] == len(ended) == res["total"]["trials"]
    strip = lambda e: {k: v for k, v in e.items() if k != "plan_s"}
    assert [strip(e) for e in ended] == [strip(e) for e in full if e["actions"] == 1]
    assert all(e["actions"] == 1 for e in js["episodes"])  # the cut step acted for nobody
    assert "Interrupted at step 2" in open(os.path.join(out, "results.md")).read()
    # --resume runs the other episodes alone and gives the uninterrupted run's episodes and metrics
    monkeypatch.setattr(episode_runner, "execute", real)
    with pytest.raises(ValueError, match="other settings.*runs"):
        evaluate(EvalConfig(scenes=scene_dir, out=out, resume=True, **dict(cfg, runs=3)))
    resumed = evaluate(EvalConfig(scenes=scene_dir, out=out, resume=True, **cfg))
    assert resumed["interrupted"] is None and resumed["resumed"] == dict(ended_before=2, ran_now=2,
                                                                          note=evaluation.RESUMED_NOTE)
    md = open(os.path.join(out, "results.md")).read()
    assert "Resumed: 2 episodes ended in an earlier run, 2 ran in this one" in md
    assert [strip(e) for e in resumed["episodes"]] == [strip(e) for e in full]
    full_total = json.load(open(tmp_path / "full" / "results.json"))["total"]
    assert {k: v for k, v in resumed["total"].items() if k != "planning_s_per_decision"} == \
        {k: v for k, v in full_total.items() if k != "planning_s_per_decision"}
    assert evaluate(EvalConfig(scenes=scene_dir, out=out, resume=True, **cfg))["resumed"] == resumed["resumed"]
    # cut after its last episode ended: nothing is run again; a file from before a setting existed
    # (here rollout_candidates, at its default) reads it as its default
    js = json.load(open(os.path.join(out, "results.json")))
    old_config = {k: v for k, v in js["config"].items() if k != "rollout_candidates"}
    with open(os.path.join(out, "results.json"), "w") as f:
        json.dump(dict(js, config=old_config, interrupted=dict(at_step=3, episodes=4, ended=4)), f)
    again = evaluate(EvalConfig(scenes=scene_dir, out=out, resume=True, **cfg))
    assert again["resumed"]["ran_now"] == 0 and again["resumed"]["ended_before"] == 4
    assert again["total"] == resumed["total"]
    with open(os.path.join(out, "results.json"), "w") as f:
        f.write("{not json")
    with pytest.raises(ValueError, match="not a results.json"):
        evaluate(EvalConfig(scenes=scene_dir, out=out, resume=True, **cfg))
    monkeypatch.setattr(episode_runner, "execute", interrupt_second)
    # the command line writes the same and exits 130
    calls.clear()
    spec = importlib.util.spec_from_file_location("evaluate_cli", os.path.join(os.path.dirname(__file__), "..",
                                                                             "evaluate.py"))
    cli = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cli)
    with pytest.raises(SystemExit) as exit_info:
        cli.main([f"--scenes={scene_dir}", f"--out={tmp_path / 'cli'}", "--planner=one-step", "--pool=tiny",
                      "--nets=stub", "--stub-rotations=4", "--runs=2", "--num-candidates=4", "--engine=cpu",
                      "--termination.max-actions=3", "--quiet", "--no-strips", "--no-videos"])
    assert exit_info.value.code == 130
    assert os.path.isfile(tmp_path / "cli" / "results.json")


def sigterm_in_a_gc_callback() -> None:
    """SIGTERM to this process while a garbage-collector callback runs (as jax's does), where
    Python drops the handler's exception (printing "Exception ignored in")."""
    import gc
    import signal

    def callback(phase, info):
        if phase == "start":
            os.kill(os.getpid(), signal.SIGTERM)
            sum(range(1000))  # bytecode for the handler to run in

    gc.callbacks.append(callback)
    try:
        gc.collect()
    finally:
        gc.callbacks.remove(callback)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # the dropped exception
def test_sigterm_is_an_interrupt_only_while_the_episodes_run():
    import signal

    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt):
        with evaluation._sigterm_as_interrupt():
            os.kill(os.getpid(), signal.SIGTERM)
    assert signal.getsignal(signal.SIGTERM) is before
    # a SIGTERM whose exception was dropped still stops the step loop at its next check
    with evaluation._sigterm_as_interrupt() as stop:
        sigterm_in_a_gc_callback()
        assert stop.is_set()
        with pytest.raises(KeyboardInterrupt, match="stop requested"):
            episode_runner._raise_if_stopped(stop)
    assert signal.getsignal(signal.SIGTERM) is before


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # the dropped exception
def test_a_sigterm_dropped_in_a_gc_callback_still_writes_the_episodes(scene_dir, tmp_path, monkeypatch):
    """The signal lands in the second step's physics, inside a gc callback: that step ends as usual,
    the third stops before planning, and results.json holds the episodes ended after two steps."""
    cfg = dict(planner="one-step", strips=False, videos=False, **FAST)
    real, calls = episode_runner.execute, []

    def sigterm_second(*a, **kw):
        calls.append(1)
        if len(calls) == 2:
            sigterm_in_a_gc_callback()
        return real(*a, **kw)

    monkeypatch.setattr(episode_runner, "execute", sigterm_second)
    out = str(tmp_path / "cut")
    res = evaluate(EvalConfig(scenes=scene_dir, out=out, **cfg))
    assert len(calls) == 2 and res["interrupted"]["at_step"] == 3
    assert os.path.isfile(os.path.join(out, "results.json"))


def test_resume_matches_weights_by_name_not_by_checkout():
    from search.evaluation_resume import _nets_key

    here = dict(nets="real", gn="/work/a/nets/weights/gn_cpu", dipn="random (tiny)")
    assert _nets_key(here) == _nets_key(dict(here, gn="/tmp/clone/nets/weights/gn_cpu"))
    assert _nets_key(here) != _nets_key(dict(here, gn="/work/a/nets/weights/gn_gpu"))


def test_results_from_before_the_closing_ramp_resume_only_with_the_fingers_shut_at_once(tmp_path):
    """A results.json without grasp_close_ramp_steps was made with the fingers shut at once (0), so
    resuming it under the new default would mix two physics in one table."""
    from search.evaluation_resume import load_interrupted

    saved = dataclasses.asdict(EvalConfig())
    del saved["grasp_close_ramp_steps"], saved["settle_max_steps"], saved["rolling_friction_m"]
    with open(tmp_path / "results.json", "w") as f:
        json.dump(dict(config=saved, episodes=[], nets="stub", interrupted=dict(at_step=1)), f)
    defaults = dataclasses.asdict(EvalConfig())
    with pytest.raises(ValueError, match="grasp_close_ramp_steps: 0 there, 20 now"):
        load_interrupted(str(tmp_path), defaults, "stub", defaults=defaults)
    old = dataclasses.asdict(EvalConfig(grasp_close_ramp_steps=0))
    with pytest.raises(ValueError, match="rolling_friction_m: 0.0 there, 0.001 now"):  # the file lacks both
        load_interrupted(str(tmp_path), old, "stub", defaults=defaults)
    old = dataclasses.asdict(EvalConfig(grasp_close_ramp_steps=0, settle_max_steps=60, rolling_friction_m=0.0))
    assert load_interrupted(str(tmp_path), old, "stub", defaults=defaults) is not None
