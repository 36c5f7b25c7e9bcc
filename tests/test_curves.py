"""Learning-curve PNGs from a run's metrics.jsonl."""

import json

import cv2
import numpy as np
import pytest

from nets import curves


def _write_run(folder, net="dipn"):
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps({"config": {"net": net}}))
    rows = [dict(step=s, split="train", variant=v, loss=1.0 / s + v, grad_norm=1.0)
            for s in (10, 20, 30) for v in (0, 1)]
    rows += [dict(step=s, split="eval", variant=v, pos_err_mm=10.0 - s / 10 - v, baseline_pos_err_mm=12.0,
                  moved_within_both=s / 100, baseline_moved_within_both=0.1) for s in (15, 30) for v in (0, 1)]
    (folder / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n{\"step\": 4")  # torn line
    return folder


def test_series_and_png(tmp_path):
    run = _write_run(tmp_path / "run")
    rows = curves.read_metrics(run)
    assert len(rows) == 10  # the torn last line is skipped
    s = curves._series(rows, "pos_err_mm")
    assert sorted(s) == ["baseline", "v0", "v1"]
    np.testing.assert_array_equal(s["v1"][0], [15, 30])
    np.testing.assert_allclose(s["v1"][1], [7.5, 6.0])
    assert len(s["baseline"][0]) == 2  # one baseline point per step, not per variant
    np.testing.assert_array_equal(curves._series(rows, "loss")["v0"][0], [10, 20, 30])
    out = curves.main([str(run)])
    img = cv2.imread(out)
    assert img.shape == (curves.H, 3 * curves.W, 3)
    assert (img != 255).any(axis=-1).mean() > 0.01  # something was drawn


def test_missing_run_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="error: .*metrics.jsonl"):
        curves.main([str(tmp_path / "nope")])
