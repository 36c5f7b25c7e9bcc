"""Episode bookkeeping and the papers' metrics (anchors §6.1), on plain numpy arrays.

Shape letters: B episodes, T steps (actions). Everything here is pure numpy so it can be tested on
hand-made logs.

Termination (``update_status``; one call per executed step):

* retrieval: success when the target is grasped; grasping another object removes it and the
  episode goes on; the episode also ends when the target has < ``lost_px`` pixels (pushed off).
* removal: success when the workspace shows < ``lost_px`` occupied pixels (DIPN's "table empty";
  objects pushed off the table therefore count as gone, as in the original).
* both: ends after more than ``max_consecutive_failures`` (10) consecutive failures (a failed
  grasp, or a push that moved no object by more than ``moved_m`` / ``moved_rad``), at the
  action cap (``action_cap``), or when the physics went bad (``SimState.ok`` False).

Metrics (``removal_metrics``, ``retrieval_metrics``), fractions in [0, 1]:

* removal (DIPN / VPG, dipn:utils/evaluate.py): completion = fraction of trials with
  >= N successful grasps (N = objects in the scene); grasp_success = mean over completed trials of
  successes / grasp attempts; action_efficiency = mean over completed trials of N / actions;
  num_actions = mean actions over completed trials.
* retrieval (VFT, vft:evaluate.py): completion = fraction of trials that grasped the target;
  grasp_success = successful grasps / grasp attempts (pooled over trials); num_actions = total
  actions / number of retrievals; action_efficiency = retrievals / total actions (= 1 / num_actions).
* both: planning_s_per_decision = mean planner wall seconds per decision (a batched planner call's
  time is split evenly over the episodes that decided in it; compile time excluded).

A metric with no trial to average over is ``None`` (JSON null).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

METRIC_KEYS = ("completion", "grasp_success", "action_efficiency", "num_actions", "planning_s_per_decision")

# end reasons
RUNNING, SUCCESS, FAILURES, CAP, LOST, PHYSICS = 0, 1, 2, 3, 4, 5
END_REASONS = {RUNNING: "running", SUCCESS: "success", FAILURES: "failures", CAP: "cap", LOST: "target_lost",
               PHYSICS: "physics_error"}

# kinds in the step log (planner kinds GRASP 0 / PUSH 1, plus "did not act")
NO_ACTION = -1


@dataclasses.dataclass(frozen=True)
class TerminationConfig:
    """Episode end rules (see the module docstring). Lengths in metres, angles in radians."""

    max_consecutive_failures: int = 10  # the episode ends when the count exceeds this
    moved_m: float = 0.01  # a push that moves no object this far (m) ...
    moved_rad: float = math.radians(10.0)  # ... or turns none this much (rad) counts as a failure
    lost_px: int = 10  # fewer pixels than this: target lost (retrieval) / table empty (removal)
    retrieval_cap: int = 20  # actions per retrieval trial
    removal_cap_per_object: int = 2  # removal cap = per_object * N + extra
    removal_cap_extra: int = 10  # see removal_cap_per_object
    max_actions: int = 0  # > 0 overrides both caps


def action_cap(task: str, num_objects: np.ndarray, cfg: TerminationConfig) -> np.ndarray:
    """[B] int action cap: retrieval 20; removal 2 N + 10; ``cfg.max_actions`` if > 0."""
    num_objects = np.asarray(num_objects)
    if cfg.max_actions > 0:
        return np.full(num_objects.shape, cfg.max_actions, np.int64)
    if task == "retrieval":
        return np.full(num_objects.shape, cfg.retrieval_cap, np.int64)
    return cfg.removal_cap_per_object * num_objects + cfg.removal_cap_extra


@dataclasses.dataclass
class EpisodeStatus:
    """Per-episode counters [B] (numpy)."""

    done: np.ndarray  # bool
    end_reason: np.ndarray  # int, END_REASONS
    actions: np.ndarray
    grasps: np.ndarray
    grasp_successes: np.ndarray
    pushes: np.ndarray
    consecutive_failures: np.ndarray
    retrieved: np.ndarray  # bool

    @staticmethod
    def start(batch: int) -> EpisodeStatus:
        z = lambda dt=np.int64: np.zeros(batch, dt)
        return EpisodeStatus(z(bool), z(), z(), z(), z(), z(), z(), z(bool))


def push_changed(poses_before: np.ndarray, poses_after: np.ndarray, active: np.ndarray,
                 moved_m: float, moved_rad: float) -> np.ndarray:
    """[B] bool: some active object moved > moved_m or turned > moved_rad. poses [B, O, 3]."""
    d = np.linalg.norm(poses_after[..., :2] - poses_before[..., :2], axis=-1)
    a = np.abs((poses_after[..., 2] - poses_before[..., 2] + np.pi) % (2 * np.pi) - np.pi)
    return np.any(active & ((d > moved_m) | (a > moved_rad)), axis=-1)


def update_status(status: EpisodeStatus, acted: np.ndarray, kind: np.ndarray, grasp_success: np.ndarray,
                  grasped_target: np.ndarray, changed: np.ndarray, goal_reached: np.ndarray,
                  target_lost: np.ndarray, physics_ok: np.ndarray, cap: np.ndarray,
                  cfg: TerminationConfig) -> EpisodeStatus:
    """Apply one executed step to the counters; episodes with ``acted`` False are unchanged.

    kind [B] (0 grasp, 1 push); grasp_success / grasped_target / changed / goal_reached (table
    empty for removal, target grasped for retrieval) / target_lost / physics_ok [B] bool; cap [B].
    """
    s = dataclasses.replace(status)
    a = acted & ~status.done
    g = a & (kind == 0)
    p = a & (kind == 1)
    s.actions = status.actions + a
    s.grasps = status.grasps + g
    s.pushes = status.pushes + p
    s.grasp_successes = status.grasp_successes + (g & grasp_success)
    s.retrieved = status.retrieved | (g & grasp_success & grasped_target)
    fail = (g & ~grasp_success) | (p & ~changed)
    s.consecutive_failures = np.where(a, np.where(fail, status.consecutive_failures + 1, 0),
                                      status.consecutive_failures)
    reason = np.full_like(status.end_reason, RUNNING)
    # precedence: success, physics, lost, failures, cap
    reason = np.where(a & (s.actions >= cap), CAP, reason)
    reason = np.where(a & (s.consecutive_failures > cfg.max_consecutive_failures), FAILURES, reason)
    reason = np.where(a & target_lost, LOST, reason)
    reason = np.where(a & ~physics_ok, PHYSICS, reason)
    reason = np.where(a & goal_reached, SUCCESS, reason)
    newly = a & (reason != RUNNING)
    s.end_reason = np.where(newly, reason, status.end_reason)
    s.done = status.done | newly
    return s


def _mean(x) -> float | None:
    x = np.asarray(x, np.float64)
    return float(x.mean()) if x.size else None


def _ratio(a, b) -> float | None:
    return float(a) / float(b) if b else None


def removal_metrics(num_objects, grasp_successes, grasps, actions, plan_s_total=0.0, decisions=0) -> dict:
    """DIPN/VPG clutter-removal metrics over trials (arrays [B]); see the module docstring."""
    n, succ, g, act = (np.asarray(x, np.float64) for x in (num_objects, grasp_successes, grasps, actions))
    done = succ >= n
    return dict(
        completion=_mean(done),
        grasp_success=_mean(succ[done] / np.maximum(g[done], 1)),
        action_efficiency=_mean(n[done] / np.maximum(act[done], 1)),
        num_actions=_mean(act[done]),
        planning_s_per_decision=_ratio(plan_s_total, decisions),
        trials=int(n.size),
    )


def retrieval_metrics(retrieved, grasp_successes, grasps, actions, plan_s_total=0.0, decisions=0) -> dict:
    """VFT target-retrieval metrics over trials (arrays [B]); see the module docstring."""
    r, succ, g, act = (np.asarray(x, np.float64) for x in (retrieved, grasp_successes, grasps, actions))
    return dict(
        completion=_mean(r > 0),
        grasp_success=_ratio(succ.sum(), g.sum()),
        action_efficiency=_ratio(r.sum(), act.sum()),
        num_actions=_ratio(act.sum(), r.sum()),
        planning_s_per_decision=_ratio(plan_s_total, decisions),
        trials=int(r.size),
    )


def task_metrics(task: str, num_objects, status: EpisodeStatus, plan_s_total: float, decisions: int) -> dict:
    """Metrics of one group of episodes (``status`` arrays restricted to that group)."""
    if task == "removal":
        return removal_metrics(num_objects, status.grasp_successes, status.grasps, status.actions,
                               plan_s_total, decisions)
    return retrieval_metrics(status.retrieved, status.grasp_successes, status.grasps, status.actions,
                             plan_s_total, decisions)


Q_BINS = (0.0, 0.5, 0.7, 0.8, 0.9, 1.0)


def grasps_by_q(episodes: list[dict], bins: tuple[float, ...] = Q_BINS) -> list[dict]:
    """The grasps of the episodes' logs (``episode_runner.step_record``) by the planner's Q when it
    grasped: one row per bin [lo, hi) (the last bin has no upper end), with grasps and successes.
    Episodes without a log add nothing."""
    edges = list(bins) + [float("inf")]
    rows = [dict(q_from=lo, q_to=hi, grasps=0, successes=0) for lo, hi in zip(edges[:-1], edges[1:])]
    for e in episodes:
        for s in e.get("log", []):
            if s["kind"] != "grasp":
                continue
            for r in rows:
                if r["q_from"] <= s["q"] < r["q_to"]:
                    r["grasps"] += 1
                    r["successes"] += int(bool(s["success"]))
                    break
    return [r for r in rows if r["grasps"]]


def grasps_by_q_markdown(episodes: list[dict]) -> str:
    """``grasps_by_q`` as a Markdown table ('' when no episode has a log with a grasp)."""
    rows = grasps_by_q(episodes)
    if not rows:
        return ""
    out = ["| planner's Q at the grasp | grasps | succeeded |", "|---|---:|---:|"]
    for r in rows:
        span = f"{r['q_from']:.1f} and above" if r["q_to"] == float("inf") else f"{r['q_from']:.1f}-{r['q_to']:.1f}"
        out.append(f"| {span} | {r['grasps']} | {r['successes'] / r['grasps']:.1%} |")
    return "\n".join(out)


def imagined_vs_real(episodes: list[dict]) -> dict | None:
    """Over every logged push followed by another action: the mean Q the planner imagined after it
    (``imagined_q``) and the mean Q it then saw on the real observation (the next action's ``q``),
    with the count (None when no push has both)."""
    pairs = [(s["imagined_q"], nxt["q"]) for e in episodes for s, nxt in zip(e.get("log", []), e.get("log", [])[1:])
             if s["kind"] == "push" and s.get("imagined_q") is not None]
    if not pairs:
        return None
    im, real = np.array(pairs, np.float64).T
    return dict(pushes=len(pairs), imagined_q=float(im.mean()), real_q=float(real.mean()),
                real_below_imagined=float((real < im).mean()))
