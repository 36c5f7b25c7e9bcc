"""Learning curves of a training run as a PNG (cv2, no plotting library).

    python -m nets.curves runs/dipn-cpu                      # -> runs/dipn-cpu/curves.png
    python -m nets.curves runs/gn-cpu --keys auc accuracy --out gn.png

One panel per key: the train loss (every logged step, all variants) and held-out metrics (each
variant a line, its ``baseline_`` twin dashed grey), against the optimiser step.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import cv2
import numpy as np

DEFAULT_KEYS = {"dipn": ("loss", "pos_err_mm", "moved_within_both"), "gn": ("loss", "auc", "accuracy")}
COLOURS = [(200, 120, 40), (40, 140, 230), (60, 170, 60), (40, 40, 200), (160, 80, 160)]  # BGR
W, H, PAD = 420, 260, 44


def read_metrics(path: str | Path) -> list[dict]:
    """The rows of a run's metrics.jsonl (a run folder or the file); a torn last line is skipped."""
    p = Path(path)
    p = p / "metrics.jsonl" if p.is_dir() else p
    if not p.exists():
        raise FileNotFoundError(f"{p}: no metrics.jsonl (not a training run folder?)")
    rows = []
    for line in p.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def _series(rows: list[dict], key: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{label: (steps, values)}: train loss per variant, or eval key (+ baseline) per variant."""
    split = "train" if key == "loss" and any("grad_norm" in r for r in rows) else "eval"
    out: dict[str, tuple[list, list]] = {}
    for r in rows:
        if r.get("split") != split:
            continue
        for name, k in ((f"v{r.get('variant', 0)}", key), ("baseline", "baseline_" + key)):
            v = r.get(k)
            if isinstance(v, (int, float)) and math.isfinite(v):
                s, y = out.setdefault(name, ([], []))
                if name == "baseline" and s and s[-1] == r["step"]:
                    continue  # one baseline per step
                s.append(r["step"])
                y.append(v)
    return {k: (np.asarray(s), np.asarray(y)) for k, (s, y) in out.items()}


def _colour(name: str) -> tuple[int, int, int]:
    return (150, 150, 150) if name == "baseline" else COLOURS[int(name[1:]) % len(COLOURS)]


def panel(rows: list[dict], key: str) -> np.ndarray:
    """One H x W BGR panel of ``key`` against the step."""
    img = np.full((H, W, 3), 255, np.uint8)
    series = _series(rows, key)
    cv2.putText(img, key, (PAD, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    if not series:
        cv2.putText(img, "no data", (W // 2 - 30, H // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
        return img
    xs = np.concatenate([s for s, _ in series.values()])
    ys = np.concatenate([y for _, y in series.values()])
    x0, x1 = float(xs.min()), float(max(xs.max(), xs.min() + 1))
    y0, y1 = float(ys.min()), float(ys.max())
    if y1 - y0 < 1e-12:
        y0, y1 = y0 - 0.5, y1 + 0.5
    y0, y1 = y0 - 0.05 * (y1 - y0), y1 + 0.05 * (y1 - y0)

    def to_px(s, y):
        u = PAD + (np.asarray(s, float) - x0) / (x1 - x0) * (W - PAD - 12)
        v = H - PAD + 14 - (np.asarray(y, float) - y0) / (y1 - y0) * (H - PAD - 14 - 26)
        return np.stack([u, v], -1).round().astype(np.int32)

    cv2.rectangle(img, (PAD, 26), (W - 12, H - PAD + 14), (120, 120, 120), 1)
    for frac in (0.0, 0.5, 1.0):
        yv = y0 + frac * (y1 - y0)
        p = to_px([x0], [yv])[0]
        cv2.putText(img, f"{yv:.3g}", (2, int(p[1]) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (80, 80, 80), 1)
        xv = x0 + frac * (x1 - x0)
        q = to_px([xv], [y0])[0]
        cv2.putText(img, f"{xv:.0f}", (int(q[0]) - 10, H - PAD + 30), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (80, 80, 80), 1)
    for name, (s, y) in sorted(series.items()):
        pts = to_px(s, y)
        colour = _colour(name)
        if name == "baseline":
            for a, b in zip(pts[:-1], pts[1:]):  # dashed: every other segment piece
                for t in np.arange(0, 1, 0.2)[::2]:
                    pa, pb = a + (b - a) * t, a + (b - a) * min(t + 0.1, 1)
                    cv2.line(img, tuple(int(c) for c in pa), tuple(int(c) for c in pb), colour, 1)
        else:
            cv2.polylines(img, [pts], False, colour, 2 if len(series) < 4 else 1, cv2.LINE_AA)
        if len(pts) == 1:  # a single eval point
            cv2.circle(img, tuple(int(c) for c in pts[0]), 3, colour, -1)
    for i, name in enumerate(sorted(series)):
        cv2.putText(img, name, (W - 90, 40 + 14 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.38, _colour(name), 1, cv2.LINE_AA)
    return img


def curves(run: str | Path, keys: tuple[str, ...] | None = None) -> np.ndarray:
    """All panels of a run side by side (two per row)."""
    rows = read_metrics(run)
    if keys is None:
        cfg = Path(run) / "config.json"
        net = json.loads(cfg.read_text())["config"].get("net", "dipn") if cfg.exists() else "dipn"
        keys = DEFAULT_KEYS[net]
    panels = [panel(rows, k) for k in keys]
    cols = min(3, len(panels))
    nrow = -(-len(panels) // cols)
    canvas = np.full((nrow * H, cols * W, 3), 255, np.uint8)
    for i, p in enumerate(panels):
        canvas[(i // cols) * H:(i // cols + 1) * H, (i % cols) * W:(i % cols + 1) * W] = p
    return canvas


def main(argv: list[str] | None = None) -> str:
    ap = argparse.ArgumentParser(prog="python -m nets.curves", description=__doc__.split("\n\n")[0])
    ap.add_argument("run", help="a training run folder (or its metrics.jsonl)")
    ap.add_argument("--keys", nargs="+", help="metrics to draw (default: by net)")
    ap.add_argument("--out", help="PNG path (default: <run>/curves.png)")
    a = ap.parse_args(argv)
    try:
        img = curves(a.run, tuple(a.keys) if a.keys else None)
    except FileNotFoundError as e:
        raise SystemExit(f"error: {e}") from None
    out = a.out or str((Path(a.run) if Path(a.run).is_dir() else Path(a.run).parent) / "curves.png")
    if not cv2.imwrite(out, img):
        raise SystemExit(f"error: could not write {out}")
    print(f"wrote {out}")
    return out


if __name__ == "__main__":
    main()
