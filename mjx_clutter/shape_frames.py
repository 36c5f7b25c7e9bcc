"""Re-derive ``scenes.SHAPE_TO_BODY`` from the CoppeliaSim benchmark files.

    python -m mjx_clutter.shape_frames            # prints the fitted table and the overlaps

CoppeliaSim gives each imported mesh its own frame, so a file's Euler angles say where that
frame points, not where our body's axes point. For each mesh set (``dipn``: DIPN's files;
``vpg``: VPG's and go-PG's) and each mesh this fits the axis-aligned rotation ``M``
(``v_body = M v_shape``, one of 24) in two steps:

1. keep the rotations that put the lowest point of every instance on the table (mean
   ``|low - 1 mm|``, each term capped at 2 cm so objects lying on others count little);
2. among those, take the one with the least summed top-down footprint overlap over all files
   of the set, the other meshes held at their current choice (two passes).

Footprints are rasterised at 1 mm with OpenCV (convex hull of each piece), not rendered.
"""

from __future__ import annotations

import collections
import glob
import itertools
import os

import cv2
import numpy as np

from mjx_clutter import geometry, scenes

SETS = {
    "dipn": ("dipn/simulation/test-cases/*.txt",),
    "vpg": ("visual-pushing-grasping/simulation/test-cases/*.txt",
            "Efficient_goal-oriented_push-grasping_synergy/simulation/test-cases/test-*.txt"),
}
PIXEL_M = 0.001


def rotations() -> list[np.ndarray]:
    """The 24 proper signed permutation matrices."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1, -1), repeat=3):
            m = np.zeros((3, 3))
            m[range(3), perm] = signs
            if np.linalg.det(m) > 0:
                out.append(m)
    return out


def load_set(mesh_set: str) -> list[list[tuple]]:
    """Per file, the on-table lines as (source name, spec, xyz in our frame, shape rotation)."""
    files = []
    for pattern in SETS[mesh_set]:
        for f in sorted(glob.glob(os.path.join(scenes.benchmarks_root(), pattern))):
            rows, _ = scenes._read_rows(f)
            files.append([(r.source, r.spec, r.xyz + scenes.COPPELIA_SHIFT_M, scenes._euler_coppelia(*r.eul))
                          for r in rows if scenes._on_table(r.xyz + scenes.COPPELIA_SHIFT_M)])
    return files


def _world_pieces(spec, xyz, rot):
    return [p.vertices() @ rot.T + xyz for p in spec.pieces]


def _mask(pieces) -> np.ndarray:
    n = int(round((geometry.X_MAX - geometry.X_MIN) / PIXEL_M))
    m = np.zeros((n, n), np.uint8)
    for v in pieces:
        px = np.round((v[:, :2] - [geometry.X_MIN, geometry.Y_MIN]) / PIXEL_M).astype(np.int32)
        cv2.fillConvexPoly(m, cv2.convexHull(px), 1)
    return m


def overlap_cm2(files, choice: dict) -> list[float]:
    """Per file, the area under two or more objects' footprints (cm^2)."""
    out = []
    for objs in files:
        masks = [_mask(_world_pieces(spec, xyz, rot @ choice[name].T)) for name, spec, xyz, rot in objs]
        shared = sum(m.astype(np.int32) for m in masks) > 1
        out.append(float(shared.sum()) * PIXEL_M ** 2 * 1e4)
    return out


def fit(files, passes: int = 2) -> tuple[dict, list[float]]:
    """({mesh name: M}, per-file overlaps) for one mesh set's ``load_set``."""
    by_mesh = collections.defaultdict(list)
    for objs in files:
        for o in objs:
            by_mesh[o[0]].append(o)
    rots = rotations()
    candidates = {}
    for name, inst in by_mesh.items():
        def z_error(m):
            lows = [scenes.lowest_offset_m(spec, rot @ m.T) + xyz[2] for _, spec, xyz, rot in inst]
            return float(np.mean(np.minimum(np.abs(np.asarray(lows) - 0.001), 0.02)))
        err = [z_error(m) for m in rots]
        candidates[name] = [m for m, e in zip(rots, err) if e < min(err) + 1e-4]
    choice = {name: c[0] for name, c in candidates.items()}
    for _ in range(passes):
        for name, cands in candidates.items():
            if len(cands) > 1:
                scores = [sum(overlap_cm2(files, {**choice, name: m})) for m in cands]
                choice[name] = cands[int(np.argmin(scores))]
    return choice, overlap_cm2(files, choice)


def main() -> None:
    for mesh_set in SETS:
        files = load_set(mesh_set)
        choice, per_file = fit(files)
        print(f"{mesh_set}: summed footprint overlap {sum(per_file):.1f} cm^2 over {len(per_file)} files "
              f"(largest {max(per_file):.1f})")
        for name in sorted(choice):
            table = scenes.SHAPE_TO_BODY[mesh_set].get(name, np.eye(3))
            same = overlap_cm2(files, {**choice, name: np.asarray(table, float)})
            agrees = abs(sum(same) - sum(per_file)) < 1e-6
            print(f"  {name}: {choice[name].astype(int).tolist()}  "
                  f"{'same footprints as' if agrees else 'DIFFERS from'} SHAPE_TO_BODY")


if __name__ == "__main__":
    main()
