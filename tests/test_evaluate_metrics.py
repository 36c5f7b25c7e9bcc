"""Episode metrics and termination rules on hand-made logs (pure numpy, no physics)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from search.episode_metrics import (
    CAP,
    FAILURES,
    LOST,
    PHYSICS,
    RUNNING,
    SUCCESS,
    EpisodeStatus,
    TerminationConfig,
    action_cap,
    grasps_by_q,
    grasps_by_q_markdown,
    imagined_vs_real,
    push_changed,
    removal_metrics,
    retrieval_metrics,
    update_status,
)


def test_removal_metrics_known_numbers():
    # trial 0: 4 objects, 4/5 grasps ok, 6 actions (complete); trial 1: 3 of 4 (incomplete);
    # trial 2: 5 objects in 5 grasps, 5 actions (complete)
    m = removal_metrics([4, 4, 5], [4, 3, 5], [5, 6, 5], [6, 10, 5], plan_s_total=3.0, decisions=21)
    assert m["completion"] == pytest.approx(2 / 3)
    assert m["grasp_success"] == pytest.approx((4 / 5 + 5 / 5) / 2)
    assert m["action_efficiency"] == pytest.approx((4 / 6 + 5 / 5) / 2)
    assert m["num_actions"] == pytest.approx(5.5)
    assert m["planning_s_per_decision"] == pytest.approx(3.0 / 21)


def test_removal_metrics_no_completed_trial_is_none():
    m = removal_metrics([3], [1], [4], [4])
    assert m["completion"] == 0.0 and m["grasp_success"] is None and m["action_efficiency"] is None


def test_retrieval_metrics_known_numbers():
    m = retrieval_metrics([True, True, False], [1, 2, 0], [1, 3, 2], [2, 4, 20])
    assert m["completion"] == pytest.approx(2 / 3)
    assert m["grasp_success"] == pytest.approx(3 / 6)
    assert m["num_actions"] == pytest.approx(26 / 2)
    assert m["action_efficiency"] == pytest.approx(2 / 26)
    assert m["planning_s_per_decision"] is None


def test_action_caps():
    cfg = TerminationConfig()
    assert action_cap("retrieval", np.array([5, 11]), cfg).tolist() == [20, 20]
    assert action_cap("removal", np.array([5, 30]), cfg).tolist() == [20, 70]
    assert action_cap("removal", np.array([5]), TerminationConfig(max_actions=3)).tolist() == [3]


def _step(s, kind, ok=False, target=False, changed=False, goal=False, lost=False, phys=True, cap=100,
          cfg=TerminationConfig()):
    one = lambda v: np.array([v])
    return update_status(s, one(True), one(kind), one(ok), one(target), one(changed), one(goal), one(lost),
                         one(phys), one(cap), cfg)


def test_more_than_ten_consecutive_failures_end_the_episode():
    s = EpisodeStatus.start(1)
    for i in range(10):  # failed grasps and pushes that change nothing
        s = _step(s, i % 2)
        assert not s.done[0]
    assert s.consecutive_failures[0] == 10
    s = _step(s, 0)
    assert s.done[0] and s.end_reason[0] == FAILURES and s.actions[0] == 11


def test_success_resets_the_failure_count():
    s = EpisodeStatus.start(1)
    for _ in range(10):
        s = _step(s, 0)
    s = _step(s, 1, changed=True)  # an effective push
    assert s.consecutive_failures[0] == 0 and not s.done[0]
    s = _step(s, 0, ok=True)  # a successful grasp of a non-target object: the episode goes on
    assert s.grasp_successes[0] == 1 and not s.retrieved[0] and not s.done[0]


def test_cap_goal_lost_physics_and_masking():
    s = EpisodeStatus.start(1)
    for _ in range(3):
        s = _step(s, 1, changed=True, cap=3)
    assert s.done[0] and s.end_reason[0] == CAP and s.pushes[0] == 3
    s2 = _step(s, 0, ok=True, target=True, goal=True)  # done episodes do not change
    assert s2.actions[0] == 3 and s2.end_reason[0] == CAP
    s = _step(EpisodeStatus.start(1), 0, ok=True, target=True, goal=True, cap=1)  # success beats cap
    assert s.end_reason[0] == SUCCESS and s.retrieved[0]
    assert _step(EpisodeStatus.start(1), 1, changed=True, lost=True).end_reason[0] == LOST
    assert _step(EpisodeStatus.start(1), 1, changed=True, phys=False).end_reason[0] == PHYSICS
    s = update_status(EpisodeStatus.start(2), np.array([True, False]), np.array([0, 0]), np.array([False] * 2),
                      np.array([False] * 2), np.array([False] * 2), np.array([False] * 2), np.array([False] * 2),
                      np.array([True] * 2), np.array([1, 1]), TerminationConfig())
    assert s.actions.tolist() == [1, 0] and s.end_reason.tolist() == [CAP, RUNNING]


def test_push_changed_thresholds():
    before = np.zeros((3, 2, 3))
    after = before.copy()
    after[0, 0, 0] = 0.011  # 1.1 cm
    after[1, 1, 2] = math.radians(11)
    after[2, 0, 0] = 0.009  # below 1 cm
    after[2, 1, 0] = 0.5  # moved, but inactive
    active = np.array([[True, True], [True, True], [True, False]])
    assert push_changed(before, after, active, 0.01, math.radians(10)).tolist() == [True, True, False]


def test_grasps_by_q_counts_each_grasp_once_in_its_bin():
    step = lambda kind, q, ok=None: dict(kind=kind, q=q, success=ok, changed=True, value=None)
    episodes = [dict(log=[step("push", 0.3), step("grasp", 0.85, True), step("grasp", 0.8, False)]),
                dict(log=[step("grasp", 0.95, True), step("grasp", 1.2, True), step("grasp", 0.69, False)]),
                dict(case="from before the log")]
    rows = {(r["q_from"], r["q_to"]): (r["grasps"], r["successes"]) for r in grasps_by_q(episodes)}
    assert rows == {(0.5, 0.7): (1, 0), (0.8, 0.9): (2, 1), (0.9, 1.0): (1, 1), (1.0, math.inf): (1, 1)}
    md = grasps_by_q_markdown(episodes)
    assert "| 0.8-0.9 | 2 | 50.0% |" in md and "| 1.0 and above | 1 | 100.0% |" in md
    assert grasps_by_q_markdown([dict(log=[step("push", 0.1)])]) == ""


def test_imagined_vs_real_pairs_each_push_with_the_next_action():
    step = lambda kind, q, im=None: dict(kind=kind, q=q, success=True, changed=True, value=None, imagined_q=im)
    episodes = [dict(log=[step("push", 0.3, 0.9), step("push", 0.5, 0.7), step("grasp", 0.85)]),
                dict(log=[step("push", 0.2, 0.6)]),  # no action after it: left out
                dict(log=[step("push", 0.2), step("grasp", 0.9)])]  # no imagined Q (random push): left out
    gap = imagined_vs_real(episodes)
    assert gap["pushes"] == 2 and gap["imagined_q"] == pytest.approx(0.8) and gap["real_q"] == pytest.approx(0.675)
    assert gap["real_below_imagined"] == 0.5
    assert imagined_vs_real([dict(log=[step("grasp", 0.9)])]) is None
