"""Where an MJX push step spends its time, and what the physics settings buy.

    python benchmarks/profile_step.py                          # CPU-sized defaults
    python benchmarks/profile_step.py --batch 8192 --variants base mjx-broadphase cg16 pyramidal --json p.json

Scenes are random flat drops of ``num_objects`` objects, settled by the C engine (a few
hundred scenes, tiled to the batch), with the pusher lowered against a random object and
travelling into it: the contact load of a push in progress. For each variant (a named set of
``PhysicsConfig`` overrides, see ``VARIANTS``) it times ``steps`` calls of ``mjx.step`` in one
jitted loop, and for the first variant (``--stages``) each stage of the step on its own:
kinematics and inertia, collision, constraint assembly, the rest of forward, the solver, and
integration; and each collision group (after the broad phase). Stage times add up to roughly
one step (each stage is timed as its own kernel).
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import tyro

from mjx_clutter import collision
from mjx_clutter import primitives as prim
from mjx_clutter._mjx import collision_driver, constraint, forward, mjx, smooth, solver
from mjx_clutter.bench import PrintedRows, pushes_at_objects, settled_scenes, time_call
from mjx_clutter.primitives import PrimitiveConfig
from mjx_clutter.world import POOLS, PhysicsConfig, make_world

# Named PhysicsConfig overrides; the base is the shipped PhysicsConfig.
VARIANTS: dict[str, dict] = {
    "base": {},
    "cg8": dict(mjx_solver="CG", mjx_iterations=8),  # the MJX backend's solver only
    "cg16": dict(mjx_solver="CG", mjx_iterations=16),
    "cg32": dict(mjx_solver="CG", mjx_iterations=32),
    "newton4": dict(mjx_iterations=4, ls_iterations=4),
    "mjx-broadphase": dict(broadphase_neighbours=0),  # MJX's own culling only (max_geom_pairs)
    "bp4": dict(broadphase_neighbours=4),
    "pyramidal": dict(cone="pyramidal"),
    "contacts96": dict(max_contact_points=96),  # the default until 2026-12-18
    "contacts48": dict(max_contact_points=48),
    "nocap": dict(max_contact_points=-1, max_geom_pairs=-1, broadphase_neighbours=0),
}


@dataclasses.dataclass(frozen=True)
class ProfileConfig:
    pool: str = "vft-10"
    num_objects: int = 10
    batch: int = 32
    scenes: int = 32  # distinct settled scenes (C engine), tiled to the batch
    steps: int = 20  # mjx.step calls per timed loop
    repeats: int = 2
    variants: tuple[str, ...] = ("base",)
    stages: bool = True  # time each stage of the step for the first variant
    groups: bool = True  # time each collision function group (geom-type pair, mesh) for the first variant
    warm_steps: int = 40  # MJX push steps taken before timing: pusher in contact
    seed: int = 0
    json: str = ""


def _mid_push_data(world, cfg: ProfileConfig):
    """[B] mjx.Data of pushes in progress, ``ctrl`` set to servo targets further along the push."""
    key = jax.random.key(cfg.seed)
    states = settled_scenes(world, key, cfg.scenes, cfg.num_objects, engine="cpu")
    pushes = pushes_at_objects(jax.random.fold_in(key, 1), states)
    pcfg = PrimitiveConfig()
    m = world.mjx_model("push")

    def one(s, a):
        qpos, qvel = prim.push_start(world, pcfg, s.qpos, s.qvel, a)
        d = mjx.make_data(m).replace(qpos=qpos, qvel=qvel, qfrc_applied=prim.antigravity(world, s.active))
        caps = world.pair_caps("push")
        ctrl = lambda t: prim.push_schedule(world, pcfg, a, t)
        d = jax.lax.fori_loop(0, cfg.warm_steps, lambda t, d: collision.step(m, d.replace(ctrl=ctrl(t)), caps), d)
        return d.replace(ctrl=prim.push_schedule(world, pcfg, a, cfg.warm_steps + cfg.steps))

    d = jax.jit(jax.vmap(one))(states, pushes)
    reps = -(-cfg.batch // cfg.scenes)
    return jax.tree.map(lambda x: jnp.concatenate([x] * reps)[: cfg.batch], d)


def _stage_fns(m, caps):
    """Each stage of mjx.step as its own function of Data (mirrors mjx forward.forward + euler)."""

    def kin(d):
        d = smooth.kinematics(m, d)
        d = smooth.com_pos(m, d)
        d = smooth.crb(m, d)
        return smooth.factor_m(m, d)

    return {
        "kinematics+inertia": kin,
        "collision": lambda d: collision_driver.collision(m, d) if caps is None else collision.collision(m, d, caps),
        "constraints": lambda d: constraint.make_constraint(m, d),
        "velocity+actuation+accel":
            lambda d: forward.fwd_acceleration(m, forward.fwd_actuation(m, forward.fwd_velocity(m, d))),
        "solver": lambda d: solver.solve(m, d),
        "integrate": lambda d: forward.euler(m, d),
    }


def _same_state(m, d0):
    """Data of model ``m`` (any physics variant: same state layout) in the state of ``d0``."""
    def one(d0):
        d = mjx.make_data(m)
        return d.replace(qpos=d0.qpos, qvel=d0.qvel, ctrl=d0.ctrl, qfrc_applied=d0.qfrc_applied)
    return jax.jit(jax.vmap(one))(d0)


def _group_rows(world, m, d, cfg: ProfileConfig) -> list[dict]:
    """Time each collision function group on its own, on the pairs the broad phase in use keeps."""
    rows = PrintedRows("group")
    caps = world.pair_caps("push")
    kin = jax.jit(jax.vmap(lambda d: smooth.kinematics(m, d)))(d)
    for key, pairs in collision_driver._geom_groups(world.push_model).items():
        fn = collision_driver._COLLISION_FUNC[key.types]
        geom = jnp.asarray(np.asarray(pairs)[:, :2])
        if caps is None:
            cap = collision_driver._numeric(world.push_model, "max_geom_pairs")
            cap = -1 if set(key.types) & collision_driver._GEOM_NO_BROADPHASE else cap
        else:
            cap = caps.get(key, -1)
        geom = geom[:cap] if -1 < cap < len(pairs) else geom
        f = jax.jit(jax.vmap(lambda d, fn=fn, key=key, geom=geom: fn(m, d, key, geom)))
        _, first, best = time_call(f, kin, repeats=cfg.repeats)
        types = "-".join(mujoco.mjtGeom(t).name[7:].lower() for t in key.types)
        meshes = ",".join(str(int(i)) for i in key.data_ids if i >= 0)
        row = dict(group=f"{types}[{meshes}]", pairs=int(geom.shape[0]), of_pairs=len(pairs), ms=1e3 * best,
                   compile_s=first - best)
        rows.append(row)
    return list(rows)


def profile(cfg: ProfileConfig) -> dict:
    rows, stages, groups = PrintedRows("row"), PrintedRows("stage"), []
    d0 = None
    for v, name in enumerate(cfg.variants):
        if name not in VARIANTS:
            raise SystemExit(f"error: unknown variant {name!r}; known: {', '.join(VARIANTS)}")
        world = make_world(POOLS[cfg.pool], PhysicsConfig(**VARIANTS[name]))
        m = world.mjx_model("push")
        t0 = time.perf_counter()
        if d0 is None:
            d0 = _mid_push_data(world, cfg)
        d = _same_state(m, d0)
        setup = time.perf_counter() - t0
        caps = world.pair_caps("push")
        loop = jax.jit(jax.vmap(lambda d: jax.lax.fori_loop(0, cfg.steps, lambda _, d: collision.step(m, d, caps), d)))
        out, first, best = time_call(loop, d, repeats=cfg.repeats)
        bad = ~jnp.all(jnp.isfinite(out.qpos), axis=-1)
        row = dict(variant=name, overrides=VARIANTS[name], batch=cfg.batch, step_ms=1e3 * best / cfg.steps,
                   env_steps_per_s=cfg.batch * cfg.steps / best, compile_s=first - best, setup_s=setup,
                   ncon=int(d._impl.contact.dist.shape[-1]), nefc=int(d._impl.efc_J.shape[-2]),
                   active_contacts=float(jnp.mean(jnp.sum(out._impl.contact.dist < 0, -1))),
                   nan_share=float(jnp.mean(bad)))
        rows.append(row)
        if cfg.stages and v == 0:
            full = jax.jit(jax.vmap(lambda d: forward.forward(m, d)))(d)
            inputs = {"kinematics+inertia": d, "collision": full, "constraints": full,
                      "velocity+actuation+accel": full, "solver": full, "integrate": full}
            for sname, fn in _stage_fns(m, caps).items():
                f = jax.jit(jax.vmap(fn))
                _, first, best = time_call(f, inputs[sname], repeats=cfg.repeats)
                srow = dict(variant=name, stage=sname, ms=1e3 * best, compile_s=first - best)
                stages.append(srow)
        if cfg.groups and v == 0:
            groups = _group_rows(world, m, d, cfg)
    info = dict(device=str(jax.devices()[0].device_kind), platform=jax.default_backend(), cpu_count=os.cpu_count(),
                jax=jax.__version__, mujoco=__import__("mujoco").__version__, python=platform.python_version(),
                pool=cfg.pool, slots=POOLS[cfg.pool].size, num_objects=cfg.num_objects, steps=cfg.steps)
    return dict(info=info, rows=list(rows), stages=list(stages), groups=groups)


def print_table(res: dict) -> None:
    i = res["info"]
    print(f"# {i['device']} ({i['platform']}), {i['cpu_count']} CPU cores; jax {i['jax']}, mujoco {i['mujoco']}; "
          f"pool {i['pool']} ({i['slots']} slots), {i['num_objects']} objects, mid-push")
    print(f"{'variant':>11} {'batch':>6} {'step ms':>8} {'env-steps/s':>12} {'ncon':>5} {'nefc':>5} "
          f"{'touching':>8} {'compile s':>9} {'nan':>5}")
    for r in res["rows"]:
        print(f"{r['variant']:>11} {r['batch']:>6} {r['step_ms']:>8.2f} {r['env_steps_per_s']:>12.0f} {r['ncon']:>5} "
              f"{r['nefc']:>5} {r['active_contacts']:>8.1f} {r['compile_s']:>9.1f} "
              f"{r['nan_share']:>5.2f}")
    if res["stages"]:
        total = sum(s["ms"] for s in res["stages"])
        print(f"# stages of one step ({res['stages'][0]['variant']}), batch {res['rows'][0]['batch']}:")
        for s in res["stages"]:
            print(f"{s['stage']:>26} {s['ms']:>8.2f} ms {100 * s['ms'] / total:>5.1f} %")
    if res.get("groups"):
        total = sum(g["ms"] for g in res["groups"])
        print("# collision groups (pairs evaluated / candidate pairs):")
        for g in sorted(res["groups"], key=lambda g: -g["ms"]):
            share = 100 * g["ms"] / total
            print(f"{g['group']:>26} {g['pairs']:>3}/{g['of_pairs']:<3} {g['ms']:>8.2f} ms {share:>5.1f} %")


def main(cfg: ProfileConfig) -> None:
    res = profile(cfg)
    print_table(res)
    if cfg.json:
        with open(cfg.json, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main(tyro.cli(ProfileConfig))
