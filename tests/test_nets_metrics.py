"""Metrics on hand-made cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nets import metrics


def test_dipn_metrics_hand_made():
    target = jnp.array([[[0.03, 0.04, np.deg2rad(20.0)], [0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]])
    pred = jnp.array([[[0.03, 0.04 + 0.006, np.deg2rad(25.0)], [0.008, 0.006, np.deg2rad(-12.0)],
                       [5.0, 5.0, 5.0]]])
    active = jnp.array([[True, True, False]])
    m = jax.jit(metrics.dipn_metrics)(pred, target, active)
    assert float(m["pos_err_mm"]) == pytest.approx((6.0 + 10.0) / 2, abs=1e-3)
    assert float(m["rot_err_deg"]) == pytest.approx((5.0 + 12.0) / 2, abs=1e-3)
    assert float(m["within_pos"]) == 1.0      # 6 mm and exactly 10 mm
    assert float(m["within_rot"]) == 0.5      # 5 deg yes, 12 deg no
    assert float(m["within_both"]) == 0.5
    # zero-motion baseline: errors are the true motions (50 mm / 20 deg and 0 / 0)
    assert float(m["baseline_pos_err_mm"]) == pytest.approx(25.0, abs=1e-3)
    assert float(m["baseline_rot_err_deg"]) == pytest.approx(10.0, abs=1e-3)
    assert float(m["baseline_within_both"]) == 0.5
    assert float(m["num_objects"]) == 2
    # only the first object moved (50 mm, 20 deg): its 6 mm / 5 deg prediction is within both
    assert float(m["num_moved"]) == 1
    assert float(m["moved_pos_err_mm"]) == pytest.approx(6.0, abs=1e-3)
    assert float(m["moved_within_both"]) == 1.0
    assert float(m["baseline_moved_within_both"]) == 0.0
    assert float(m["baseline_moved_pos_err_mm"]) == pytest.approx(50.0, abs=1e-3)


def test_rotation_error_wraps():
    _, rot = metrics.pose_errors(jnp.array([0.0, 0.0, np.deg2rad(179.0)]),
                                 jnp.array([0.0, 0.0, np.deg2rad(-179.0)]))
    assert float(rot) == pytest.approx(2.0, abs=1e-3)


def test_auc_hand_made_and_ties():
    f = jax.jit(metrics.binary_auc)
    assert float(f(jnp.array([0.9, 0.8, 0.1, 0.2]), jnp.array([1, 1, 0, 0]))) == 1.0
    assert float(f(jnp.array([0.1, 0.2, 0.9, 0.8]), jnp.array([1, 1, 0, 0]))) == 0.0
    # pos {0.5, 0.7}, neg {0.5, 0.2}: pairs (0.5 vs 0.5) tie = 1/2, others 3 wins -> 3.5 / 4
    assert float(f(jnp.array([0.5, 0.7, 0.5, 0.2]), jnp.array([1, 1, 0, 0]))) == 0.875
    # invalid entries are ignored; no negatives -> NaN
    v = jnp.array([True, True, True, False])
    assert float(f(jnp.array([0.5, 0.7, 0.1, 0.9]), jnp.array([1, 1, 0, 0]), v)) == 1.0
    assert np.isnan(float(f(jnp.array([0.5, 0.7]), jnp.array([1, 1]))))
    # agrees with the O(N^2) definition on random data
    rng = np.random.default_rng(0)
    s, y = rng.integers(0, 8, 200) / 8.0, rng.random(200) < 0.4
    pos, neg = s[y], s[~y]
    want = ((pos[:, None] > neg[None]) + 0.5 * (pos[:, None] == neg[None])).mean()
    assert float(f(jnp.asarray(s), jnp.asarray(y))) == pytest.approx(want, abs=1e-6)


def test_gn_metrics_hand_made():
    scores = jnp.array([0.9, 0.6, 0.4, 0.2, 0.7])
    labels = jnp.array([True, False, True, False, True])
    m = metrics.gn_metrics(scores, labels, threshold=0.5)
    # predicted positive: 0.9 (T), 0.6 (F), 0.7 (T) -> precision 2/3; correct: 0.9, 0.2, 0.7 -> 3/5
    assert float(m["accuracy"]) == pytest.approx(0.6)
    assert float(m["precision"]) == pytest.approx(2 / 3)
    assert float(m["recall"]) == pytest.approx(2 / 3)
    # pos {0.9, 0.4, 0.7} vs neg {0.6, 0.2}: wins 2 + 1 + 2 = 5 of 6
    assert float(m["auc"]) == pytest.approx(5 / 6)
    assert float(m["positive_rate"]) == pytest.approx(0.6) and int(m["num"]) == 5
    m = metrics.gn_metrics(scores, labels, threshold=0.95)
    assert np.isnan(float(m["precision"]))
