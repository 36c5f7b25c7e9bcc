"""Pictures of episodes: an image strip (one panel per observation) and an MP4 (cv2, mp4v).

A panel is the 224 x 224 colour heightmap (row = x, col = y, drawn as an image) scaled x2, with
the action taken from it: a push as a white arrow (start -> end), a grasp as a bar across the
jaws' closing direction, green if it succeeded, red if not; and a caption. A push panel can
carry a column on its right: for VFT the imagined outcomes of the root's best children (best
first, each with its push, best return v and visits n), as the search saw them; for the one-step
planners the best-scored pushes' imagined outcomes (v: grasp Q after the push).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

import cv2
import numpy as np

from mjx_clutter import geometry

SCALE = 2


def _to_px(xy) -> tuple[int, int]:
    r, c = np.asarray(geometry.world_to_pixel(np.asarray(xy, np.float64)))
    return int(c * SCALE), int(r * SCALE)


def panel(colour: np.ndarray, caption: str, push: tuple | None = None, grasp: tuple | None = None) -> np.ndarray:
    """colour [H, W, 3] uint8 RGB -> BGR panel [2H, 2W, 3].

    push: (start_xy_m [2], end_xy_m [2]); grasp: (xy_m [2], angle_rad, success bool).
    """
    img = np.ascontiguousarray(np.asarray(colour)[:, :, ::-1]).copy()
    img = cv2.resize(img, (img.shape[1] * SCALE, img.shape[0] * SCALE), interpolation=cv2.INTER_NEAREST)
    if push is not None:
        cv2.arrowedLine(img, _to_px(push[0]), _to_px(push[1]), (255, 255, 255), 2, tipLength=0.2)
    if grasp is not None:
        xy, ang, ok = grasp
        d = 0.045 * np.array([math.cos(ang), math.sin(ang)])
        c = np.asarray(xy, np.float64)
        cv2.line(img, _to_px(c - d), _to_px(c + d), (0, 255, 0) if ok else (0, 0, 255), 3)
        cv2.circle(img, _to_px(c), 4, (0, 255, 0) if ok else (0, 0, 255), -1)
    cv2.putText(img, caption, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def foresight_column(children: Sequence[dict], height: int, slots: int = 3) -> np.ndarray:
    """Column [height, height // slots, 3] BGR of up to ``slots`` imagined children, top down.

    children: dicts of colour [H, W, 3] uint8 RGB, push (start_xy_m, end_xy_m), value, visits
    (-1: not from a search, left off the label).
    """
    side = height // slots
    col = np.zeros((height, side, 3), np.uint8)
    for j, c in enumerate(children[:slots]):
        big = panel(c["colour"], "", push=c["push"])
        thumb = cv2.resize(big, (side, side), interpolation=cv2.INTER_AREA)
        label = f"#{j + 1} v{c['value']:.2f}" + (f" n{c['visits']}" if c["visits"] >= 0 else "")  # n: search visits
        cv2.putText(thumb, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, (255, 255, 255), 1, cv2.LINE_AA)
        cv2.rectangle(thumb, (0, 0), (side - 1, side - 1), (90, 90, 90), 1)
        col[j * side:(j + 1) * side] = thumb
    return col


def episode_panels(frames: Sequence[np.ndarray], steps: Sequence[dict], title: str) -> list[np.ndarray]:
    """Panels for observations ``frames`` [T+1] and the actions ``steps`` [T] taken from them.

    Each step dict: kind ("push" | "grasp"), push (start, end), grasp (xy, angle), success, changed,
    and optionally foresight (``foresight_column``'s children). Panel t shows observation t with
    action t drawn on it; the last panel shows the final scene. If any step has foresight, every
    panel gets the column (empty where a step has none), so all panels keep one size.
    """
    panels = _action_panels(frames, steps, title)
    if not any(s.get("foresight") for s in steps):
        return panels
    columns = [s.get("foresight") or [] for s in steps] + [[]]  # the final panel has no action
    return [np.concatenate([p, foresight_column(c, p.shape[0])], 1) for p, c in zip(panels, columns)]


def _action_panels(frames: Sequence[np.ndarray], steps: Sequence[dict], title: str) -> list[np.ndarray]:
    out = []
    for t, f in enumerate(frames):
        if t < len(steps):
            s = steps[t]
            if s["kind"] == "push":
                cap = f"{title} {t + 1}: push{'' if s['changed'] else ' (no change)'}"
                out.append(panel(f, cap, push=s["push"]))
            else:
                cap = f"{title} {t + 1}: grasp {'ok' if s['success'] else 'failed'}"
                out.append(panel(f, cap, grasp=(s["grasp"][0], s["grasp"][1], s["success"])))
        else:
            out.append(panel(f, f"{title}: end"))
    return out


def write_strip(path: str, panels: Sequence[np.ndarray], per_row: int = 6) -> None:
    """Panels in rows of ``per_row`` as one PNG."""
    h, w = panels[0].shape[:2]
    rows = []
    for i in range(0, len(panels), per_row):
        row = list(panels[i:i + per_row])
        row += [np.zeros((h, w, 3), np.uint8)] * (per_row - len(row)) if len(panels) > per_row else []
        rows.append(np.concatenate(row, 1))
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    cv2.imwrite(path, np.concatenate(rows, 0))


def write_video(path: str, panels: Sequence[np.ndarray], fps: float = 1.0) -> bool:
    """MP4 (mp4v) with one panel per frame; False if OpenCV could not open the writer."""
    h, w = panels[0].shape[:2]
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    vw = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not vw.isOpened():
        return False
    for p in panels:
        vw.write(p)
    vw.release()
    return True
