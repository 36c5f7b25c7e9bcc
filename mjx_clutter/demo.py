"""A quick look at the simulator: a VFT hard case, a scripted push and a grasp, on both engines.

    python -m mjx_clutter.demo [--scene vft-hard:0] [--out runs/demo] [--engine cpu|mjx]

Loads a benchmark case, pushes the target's nearest neighbour away from the target, then grasps
the target across its narrow side, and writes ``strip.png`` (observation before / after each
action, push arrow, grasp marker and outcome) and ``demo.json``. The scripted policy is only
there to exercise the primitives; the planners live in ``search/``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time

import cv2
import jax
import numpy as np
import tyro

from mjx_clutter import geometry, render, scenes, sim
from mjx_clutter.sim_cpu import CpuBackend
from mjx_clutter.state import scene_to_state, stack
from mjx_clutter.types import GraspAction, PushAction
from mjx_clutter.world import make_world


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    scene: str = "vft-hard:0"  # SET:INDEX of a benchmark set, or a scene file
    pool: str = "vft"
    engine: str = "cpu"  # cpu (MuJoCo C, no compile) or mjx
    out: str = "runs/demo"


def panel(obs, text: str, arrow=None, grasp=None) -> np.ndarray:
    """A 224x224 colour heightmap as BGR with annotations (row = x, col = y; drawn as image)."""
    img = np.ascontiguousarray(np.asarray(obs.colour)[:, :, ::-1]).copy()
    img = cv2.resize(img, (448, 448), interpolation=cv2.INTER_NEAREST)
    to_px = lambda xy: tuple(int(v * 2) for v in np.asarray(geometry.world_to_pixel(np.asarray(xy)))[::-1])
    if arrow is not None:
        cv2.arrowedLine(img, to_px(arrow[0]), to_px(arrow[1]), (255, 255, 255), 2, tipLength=0.2)
    if grasp is not None:
        (xy, ang, ok) = grasp
        c = np.asarray(xy)
        d = 0.045 * np.array([math.cos(ang), math.sin(ang)])
        cv2.line(img, to_px(c - d), to_px(c + d), (0, 255, 0) if ok else (0, 0, 255), 3)
    cv2.putText(img, text, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def main(cfg: DemoConfig) -> dict:
    world = make_world(cfg.pool)
    if ":" in cfg.scene and not os.path.exists(cfg.scene):
        name, idx = cfg.scene.split(":")
        path = scenes.scene_set_files(name)[int(idx)]
    else:
        path = cfg.scene
    scene = scenes.load_scene(world, path)
    state = stack([scene_to_state(world, scene)])
    t0 = time.perf_counter()
    if cfg.engine == "cpu":
        cpu = CpuBackend(world)
        settle, push, grasp = cpu.settle, cpu.push, cpu.grasp
    else:
        push, grasp, settle = sim.batched(world)
    observe = jax.jit(jax.vmap(lambda s: render.observe(world, s)))
    state = settle(state)
    obs0 = observe(state)
    poses = np.asarray(state.poses())[0]
    active = np.asarray(state.active)[0]
    target = int(scene.target) if int(scene.target) >= 0 else int(np.flatnonzero(active)[0])
    others = [s for s in np.flatnonzero(active) if s != target]
    frames = [panel(jax.tree.map(lambda x: x[0], obs0), os.path.basename(path))]
    log = dict(scene=path, engine=cfg.engine, target_slot=target)
    if others:
        # slide the target out sideways: the first of 16 directions whose start point is clear
        depth = np.asarray(obs0.depth)[0]
        for k in range(16):
            ang = k * math.pi / 8
            start = poses[target, :2] - 0.06 * np.array([math.cos(ang), math.sin(ang)])
            r, c = np.round(np.asarray(geometry.world_to_pixel(start))).astype(int)
            if (depth[max(r - 5, 0) : r + 6, max(c - 5, 0) : c + 6] < geometry.OCCUPIED_DEPTH_M).all():
                break  # an 11 x 11 px window around the start is free, as VFT checks
        action = stack([PushAction.make(start, ang)])
        state = push(state, action)
        obs1 = observe(state)
        frames.append(panel(jax.tree.map(lambda x: x[0], obs1), "push target",
                            arrow=(start, np.asarray(action.end_xy_m)[0])))
        log["push"] = dict(start_xy_m=start.tolist(), angle_rad=ang, ok=bool(np.asarray(state.ok)[0]))
    poses = np.asarray(state.poses())[0]
    top = float(np.asarray(state.slot_qpos())[0, target, 2] + world.half_height_m[target])
    size = world.size_m[target]
    yaw = poses[target, 2] + (0.0 if size[0] <= size[1] else math.pi / 2)  # close across the narrow side
    g = stack([GraspAction.make(poses[target, :2], yaw, max(top - 0.04, 0.005))])
    state, success, slot = grasp(state, g)
    obs2 = observe(state)
    ok = bool(np.asarray(success)[0])
    frames.append(panel(jax.tree.map(lambda x: x[0], obs2), f"grasp {'ok' if ok else 'failed'}",
                        grasp=(poses[target, :2], yaw, ok)))
    log["grasp"] = dict(success=ok, slot=int(np.asarray(slot)[0]), target_retrieved=int(np.asarray(slot)[0]) == target)
    log["wall_s"] = time.perf_counter() - t0
    os.makedirs(cfg.out, exist_ok=True)
    cv2.imwrite(os.path.join(cfg.out, "strip.png"), np.concatenate(frames, 1))
    with open(os.path.join(cfg.out, "demo.json"), "w") as f:
        json.dump(log, f, indent=1)
    print(json.dumps(log, indent=1))
    print(f"wrote {os.path.join(cfg.out, 'strip.png')}")
    return log


if __name__ == "__main__":
    main(tyro.cli(DemoConfig))
