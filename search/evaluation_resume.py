"""Resuming an interrupted evaluation (``evaluate.py ... --resume``).

An evaluation stopped by Ctrl-C or SIGTERM writes ``results.json`` with ``"interrupted"`` set and
the episodes that were still running marked ``end_reason: "running"``. Every episode's seeds come
from its (case, run) alone (``fold_in(fold_in(key(seed), case), run)``) and the rows of a batch do
not affect each other, so running only those episodes again, from their start, gives what the
uninterrupted run would have given. ``load_interrupted`` reads the earlier file and checks that
it was made with the same settings; ``merge`` puts the earlier ended episodes and the new ones
back into one ``BatchResult`` in the usual case-major order, so the metrics and tables are made
as for a run that was never cut.
"""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np

from mjx_clutter.config_diff import resume_differences
from mjx_clutter.primitives import LEGACY_VALUES
from search.episode_metrics import END_REASONS, EpisodeStatus
from search.episode_runner import BatchResult, Case, episode_pairs

# settings that do not change what an episode does
_FREE = ("out", "quiet", "resume", "strips", "videos")
_REASON_CODES = {v: k for k, v in END_REASONS.items()}
_ENDED = dict(done=True, consecutive_failures=0)
_RECORD_KEYS = ("case", "run", "grid", "num_objects", "actions", "grasps", "grasp_successes", "pushes", "retrieved",
                "end_reason", "plan_s", "decisions", "left_in_workspace", "left_outside_workspace",
                "left_workspace_after")


@dataclasses.dataclass(frozen=True)
class Prior:
    """What an interrupted ``results.json`` holds: its results and the records of its ended episodes."""

    path: str
    results: dict
    ended: dict  # (case name, run) -> episode record

    @property
    def complete(self) -> bool:
        return not self.results.get("interrupted")


def _nets_key(nets) -> object:
    """The net description with checkpoint paths cut to their last two parts, so a run resumed
    from another checkout (or machine) of the same weights matches."""
    if isinstance(nets, dict):
        return {k: _nets_key(v) for k, v in nets.items()}
    if isinstance(nets, str) and os.sep in nets:
        return "/".join(os.path.normpath(nets).split(os.sep)[-2:])
    return nets


def load_interrupted(out: str, config: dict, nets, defaults: dict | None = None) -> Prior | None:
    """The earlier results in ``out``/results.json (None if there is none), checked against this
    run's ``config`` (``dataclasses.asdict`` of the EvalConfig) and net description; ValueError
    when the file is not one evaluate.py wrote or was made with other settings. ``defaults``
    (``asdict`` of a default EvalConfig): the values of settings added since the file was written."""
    path = os.path.join(out, "results.json")
    if not os.path.exists(path):
        return None
    try:
        with open(path) as f:
            results = json.load(f)
        old = results["config"]
        if not isinstance(old, dict):
            raise TypeError(f"config is {type(old).__name__}, not an object")
        records = [dict({k: e[k] for k in _RECORD_KEYS}, log=e.get("log", [])) for e in results["episodes"]]
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        raise ValueError(f"--resume: {path} is not a results.json this version of evaluate.py wrote "
                         f"({type(e).__name__}: {e})") from None
    diff = resume_differences(old, config, defaults, free=_FREE, legacy=LEGACY_VALUES)
    if diff:
        shown = ", ".join(f"{k}: {a} there, {b} now" for k, a, b in diff[:4])
        raise ValueError(f"--resume: {path} was made with other settings ({shown}); resume with the same "
                         f"flags, or pick another --out")
    if _nets_key(json.loads(json.dumps(results.get("nets")))) != _nets_key(json.loads(json.dumps(nets))):
        raise ValueError(f"--resume: {path} used the nets {results.get('nets')!r}, this run {nets!r}")
    if results.get("sweep"):
        raise ValueError(f"--resume: {path} holds a sweep; only single-setting evaluations resume")
    ended = {(r["case"], r["run"]): r for r in records if r["end_reason"] != "running"}
    return Prior(path, results, ended)


def episodes_to_run(prior: Prior, cases: list[Case], runs: int) -> np.ndarray:
    """Indices (case-major, as ``run_batch(episodes=...)`` takes them) of the episodes the earlier
    run did not finish."""
    names = {c.name for c in cases}
    stray = sorted({name for name, _ in prior.ended} - names)
    if stray:
        raise ValueError(f"--resume: {prior.path} has episodes of cases this run does not load: {stray[:3]}")
    return np.array([i for i, (c, r) in enumerate(zip(*episode_pairs(len(cases), runs)))
                     if (cases[c].name, int(r)) not in prior.ended], np.int64)


def merge(res: BatchResult | None, todo: np.ndarray, prior: Prior, cases: list[Case], runs: int) -> BatchResult:
    """All cases x runs in case-major order: ``res`` (the episodes ``todo``, run now; None when
    there were none) beside the prior run's ended episodes. One grid point."""
    if res is None:
        z = np.zeros(0, np.int64)
        res = BatchResult(EpisodeStatus.start(0), z, z, z, z, np.zeros(0), z, np.zeros((0, 0), np.int32), {},
                          0.0, 0.0, 0.0, 0, z, z, [], step_log=[])
    case_idx, run_idx = episode_pairs(len(cases), runs)
    n = len(case_idx)
    pos = np.full(n, -1, np.int64)  # where each episode is in res (-1: from the prior run)
    pos[todo] = np.arange(len(todo))
    recs = [None if pos[i] >= 0 else prior.ended[(cases[case_idx[i]].name, int(run_idx[i]))] for i in range(n)]

    def column(key: str, from_res: np.ndarray, dtype) -> np.ndarray:
        out = np.zeros(n, dtype)
        for i, rec in enumerate(recs):
            if rec is None:
                out[i] = from_res[pos[i]]
            elif key in _ENDED:  # an ended episode: done, and its failure streak no longer counts
                out[i] = _ENDED[key]
            else:
                out[i] = _REASON_CODES[rec[key]] if key == "end_reason" else rec[key]
        return out

    st = res.status
    status = EpisodeStatus(
        done=column("done", st.done, bool),
        end_reason=column("end_reason", st.end_reason, np.int64),
        actions=column("actions", st.actions, np.int64),
        grasps=column("grasps", st.grasps, np.int64),
        grasp_successes=column("grasp_successes", st.grasp_successes, np.int64),
        pushes=column("pushes", st.pushes, np.int64),
        consecutive_failures=column("consecutive_failures", st.consecutive_failures, np.int64),
        retrieved=column("retrieved", st.retrieved, bool))
    kinds = np.full((n, res.kinds.shape[1]), -1, np.int32)
    kinds[todo] = res.kinds
    lost_at = [res.lost_at[pos[i]] if rec is None else [tuple(x) for x in rec["left_workspace_after"]]
               for i, rec in enumerate(recs)]
    step_log = [res.step_log[pos[i]] if rec is None else rec["log"] for i, rec in enumerate(recs)]
    return BatchResult(
        status=status, num_objects=np.array([cases[c].num_objects for c in case_idx]), case_index=case_idx,
        run_index=run_idx, grid_index=np.zeros(n, np.int64), plan_s=column("plan_s", res.plan_s, np.float64),
        decisions=column("decisions", res.decisions, np.int64), kinds=kinds,
        media={int(todo[j]): m for j, m in res.media.items()}, compile_s=res.compile_s, plan_wall_s=res.plan_wall_s,
        physics_wall_s=res.physics_wall_s, steps=res.steps,
        left_in_workspace=column("left_in_workspace", res.left_in_workspace, np.int64),
        left_outside_workspace=column("left_outside_workspace", res.left_outside_workspace, np.int64),
        lost_at=lost_at, interrupted=res.interrupted, step_log=step_log)
