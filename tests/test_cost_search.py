"""benchmarks/cost_search.py: the per-decision totals follow the search's call counts."""

from __future__ import annotations

import pytest
from conftest import bench_script


def _module():
    return bench_script("cost_search")


def test_totals_add_up_and_scale_with_the_budget(tmp_path):
    cs = _module()
    small = cs.main(cs.CostArgs(iterations=2, num_candidates=8, rollout_candidates=2, json=str(tmp_path / "c.json")))
    rows = {r["piece"].split(",")[0]: r for r in small["rows"]}
    assert rows["GN map"]["calls_per_iteration"] == 4  # the new node + one per roll-out step (depth 4)
    assert [r["calls_per_iteration"] for r in small["rows"][1:]] == [1, 1, 2, 2]  # K children once, m picks twice
    total = sum(r["gflop"] * r["calls_per_iteration"] * 2 for r in small["rows"])
    assert small["tflop_per_decision"] * 1e3 == pytest.approx(total, rel=1e-6)
    assert sum(r["share"] for r in small["rows"]) == pytest.approx(1.0)
    assert small["tflop_s_needed"] == pytest.approx(20 * small["tflop_per_decision"])
    double = cs.main(cs.CostArgs(iterations=4, num_candidates=8, rollout_candidates=2))
    assert double["tflop_per_decision"] == pytest.approx(2 * small["tflop_per_decision"], rel=1e-6)
    assert (tmp_path / "c.json").exists()


def test_bad_depth_is_refused():
    cs = _module()
    with pytest.raises(SystemExit, match="max-depth"):
        cs.main(cs.CostArgs(max_depth=1))
