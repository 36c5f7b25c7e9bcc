"""Pictures of VFT search trees: one row of nodes per depth, edges to the parent, each node
coloured by its best return and sized by its visits, the executed root child ringed in white.

The planner reports a tree as ``tree_summary`` (a few [N] arrays per search, no images), so the
evaluation can draw the trees of its recorded episodes after the fact.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

import cv2
import jax.numpy as jnp
import numpy as np

from search.tree import ROOT, Tree

VALUE_MAX = 1.2  # colour scale top: grasp Q can exceed 1 a little


def tree_summary(tree: Tree, chosen_child: jnp.ndarray) -> dict:
    """The arrays a picture needs, [N] each: parent (-1: none), action_index, depth, used,
    visits, reward, best (best single return, -inf if never backed up), and chosen [] int32:
    the node of the executed root child (-1 if none)."""
    chosen = tree.children_index[ROOT, jnp.maximum(chosen_child, 0)]
    return dict(parent=tree.parent, action_index=tree.action_index, depth=tree.depth, used=tree.used,
                visits=tree.visits, reward=tree.reward, best=tree.top_returns[:, 0],
                chosen=jnp.where(chosen_child >= 0, chosen, -1).astype(jnp.int32))


def layout(parent: np.ndarray, action_index: np.ndarray, used: np.ndarray) -> np.ndarray:
    """x in [0, 1] per node [N] (nan for unused slots): leaves spread evenly in depth-first
    order (children by candidate index), each parent centred over its first and last child."""
    n = len(parent)
    kids: list[list[int]] = [[] for _ in range(n)]
    for i in range(n):
        if used[i] and parent[i] >= 0:
            kids[int(parent[i])].append(i)
    for k in kids:
        k.sort(key=lambda i: int(action_index[i]))
    x = np.full(n, np.nan)
    leaves = 0
    stack = [(ROOT, False)]
    order: list[int] = []
    while stack:  # iterative depth-first walk (trees can be 150+ deep in principle)
        i, seen = stack.pop()
        if not kids[i]:
            x[i] = leaves
            leaves += 1
        elif not seen:
            stack.append((i, True))
            stack.extend((c, False) for c in reversed(kids[i]))
        else:
            order.append(i)
    for i in order:  # post-order: children placed before parents
        x[i] = 0.5 * (x[kids[i][0]] + x[kids[i][-1]])
    return (x + 0.5) / max(leaves, 1)


def draw_tree(summary: dict, title: str, width: int = 1200, level_px: int = 90) -> np.ndarray:
    """BGR image [H, width, 3] of one search tree (``tree_summary`` as numpy)."""
    s = {k: np.asarray(v) for k, v in summary.items()}
    used = s["used"].astype(bool)
    depth = np.where(used, s["depth"], 0)
    levels = int(depth.max()) + 1
    top, margin = 46, 16
    img = np.zeros((top + 36 + (levels - 1) * level_px + margin, width, 3), np.uint8)  # 36: biggest node
    x = layout(s["parent"], s["action_index"], used)
    px = lambda i: (int(margin + x[i] * (width - 2 * margin)), int(top + 14 + depth[i] * level_px))
    for i in np.flatnonzero(used):
        if s["parent"][i] >= 0:
            cv2.line(img, px(int(s["parent"][i])), px(i), (90, 90, 90), 1, cv2.LINE_AA)
    chosen = int(s["chosen"])
    if chosen >= 0:
        cv2.line(img, px(ROOT), px(chosen), (255, 255, 255), 2, cv2.LINE_AA)
    best = np.where(np.isfinite(s["best"]), s["best"], s["reward"])
    shade = np.clip(best / VALUE_MAX, 0.0, 1.0)
    colours = cv2.applyColorMap((shade * 255).astype(np.uint8)[:, None], cv2.COLORMAP_VIRIDIS)[:, 0]
    for i in sorted(np.flatnonzero(used), key=lambda i: s["visits"][i]):  # big nodes on top
        r = int(min(3 + 1.5 * math.sqrt(max(int(s["visits"][i]), 0)), 16))
        cv2.circle(img, px(i), r, tuple(int(c) for c in colours[i]), -1, cv2.LINE_AA)
        if i == chosen:
            cv2.circle(img, px(i), r + 3, (255, 255, 255), 2, cv2.LINE_AA)
    n_used = int(used.sum())
    head = (f"{title}: {n_used} nodes, depth {levels - 1}, root q {float(s['reward'][ROOT]):.2f}, "
            f"best return {float(best[chosen]) if chosen >= 0 else float('nan'):.2f}")
    cv2.putText(img, head, (margin, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(img, f"colour: best return 0 .. {VALUE_MAX} (viridis); size: visits; white: executed child",
                (margin, 38), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (170, 170, 170), 1, cv2.LINE_AA)
    return img


def write_trees(path: str, summaries: Sequence[tuple[str, dict]]) -> None:
    """The trees [(title, summary)] stacked top to bottom as one PNG."""
    imgs = [draw_tree(sm, t) for t, sm in summaries]
    w = max(i.shape[1] for i in imgs)
    imgs = [np.pad(i, ((0, 4), (0, w - i.shape[1]), (0, 0)), constant_values=40) for i in imgs]
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    cv2.imwrite(path, np.concatenate(imgs, 0))
