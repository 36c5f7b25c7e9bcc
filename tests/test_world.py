"""Object library, pool model and scene files."""

import os
import re

import mujoco
import numpy as np
import pytest

from mjx_clutter import objects as objlib
from mjx_clutter import scenes
from mjx_clutter.world import make_world


def test_library_sizes_match_reference():
    expect = {
        "vft/cube": (0.045, 0.045, 0.045), "vft/rect": (0.045, 0.09, 0.045), "vft/half_cube": (0.0225, 0.045, 0.045),
        "vft/cylinder": (0.044, 0.044, 0.045), "vft/half_cylinder": (0.044, 0.022, 0.045),
        "vft/triangle": (0.09, 0.045, 0.045), "vft/concave": (0.09, 0.045, 0.045),
        "dipn/cube": (0.05, 0.05, 0.05), "dipn/rect": (0.10, 0.05, 0.05), "dipn/cylinder": (0.048, 0.048, 0.05),
    }
    for name, size in expect.items():
        spec = objlib.get(name)
        verts = np.concatenate([p.vertices() for p in spec.pieces])
        np.testing.assert_allclose(verts.max(0) - verts.min(0), size, atol=1e-3, err_msg=name)
        np.testing.assert_allclose((verts.max(0) + verts.min(0)) / 2, 0.0, atol=1e-9, err_msg=name)
    assert len(objlib.VFT_OBJECTS) == 7 and len(objlib.DIPN_OBJECTS) == 8


def test_pieces_are_convex_and_low_vertex():
    for spec in objlib.LIBRARY.values():
        for p in spec.pieces:
            v, hp = p.vertices(), p.halfplanes()
            assert len(v) <= 32, spec.name
            assert (v @ hp[:, :3].T <= hp[:, 3] + 1e-9).all(), spec.name  # vertices inside every face
    assert len(objlib.get("vft/concave").pieces) == 3


def test_pool_model_layout_and_mass():
    w = make_world("vft")
    o = w.num_slots
    assert w.push_model.nq == 7 * o + 9 and w.grasp_model.nv == w.push_model.nv
    np.testing.assert_allclose(w.slot_mass, 0.1, rtol=1e-6)
    # pushes never pay for fingers, grasps never for the pusher
    fingers = [w.push_model.geom(i) for i in range(w.push_model.ngeom) if w.push_model.geom(i).bodyid in
               (w.push_model.body("finger_a").id, w.push_model.body("finger_b").id)]
    assert all(g.contype == 0 and g.conaffinity == 0 for g in fingers)


def test_mjx_solver_override_leaves_the_c_model_alone():
    import mujoco

    from mjx_clutter.world import POOLS, PhysicsConfig

    w = make_world(POOLS["tiny"], PhysicsConfig(mjx_solver="CG", mjx_iterations=16))
    m = w.mjx_model("push")
    assert int(m.opt.solver) == mujoco.mjtSolver.mjSOL_CG and m.opt.iterations == 16
    assert w.push_model.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON and w.push_model.opt.iterations == 8
    same = make_world(POOLS["tiny"]).mjx_model("push")  # default: MJX uses the C engine's settings
    assert int(same.opt.solver) == mujoco.mjtSolver.mjSOL_NEWTON and same.opt.iterations == 8


@pytest.mark.parametrize("name", ["vft-simple", "vft-hard", "dipn-hard", "vpg-hard", "gopg"])
def test_every_benchmark_file_loads(name):
    pool = "vft" if name.startswith("vft") else "dipn"
    w = make_world(pool)
    files = scenes.scene_set_files(name)
    assert len(files) == {"vft-simple": 10, "vft-hard": 22, "dipn-hard": 10, "vpg-hard": 11, "gopg": 10}[name]
    for f in files:
        sc = scenes.load_scene(w, f)
        n = int(np.asarray(sc.active).sum())
        if name.startswith("vft"):
            assert n == sum(1 for line in open(f) if line.strip())
            t = int(sc.target)
            assert t >= 0 and tuple(np.asarray(sc.colour)[t]) == (78, 121, 167)  # line 1 is the blue target
        if name == "dipn-hard":
            assert n == int(os.path.basename(f).split("-")[-1].split(".")[0])


def test_outside_lines_dropped_as_originals():
    w = make_world("dipn")
    counts = [int(np.asarray(scenes.load_scene(w, f).active).sum()) for f in scenes.scene_set_files("vpg-hard")]
    # README counts by x, y only (09: 6); its 8th line sits at z = -686 m, never on the table: dropped.
    assert counts == [4, 5, 3, 5, 5, 6, 3, 6, 6, 5, 4]


def test_pool_too_small_is_a_clear_error(tiny_world):
    f = scenes.scene_set_files("vft-hard")[13]  # 4 cubes + 7 rects
    with pytest.raises(ValueError, match="needs 7 x vft/rect but the pool has 1"):
        scenes.load_scene(tiny_world, f)


def test_pool_from_manifest_pairs():
    from mjx_clutter.world import POOLS, PoolConfig

    assert PoolConfig.from_pairs([["vft/cube", 2], ["vft/rect", 1], ["vft/cylinder", 1]]) == POOLS["tiny"]
    with pytest.raises(ValueError, match="list of \\[object name, count\\] pairs"):
        PoolConfig.from_pairs([["vft/cube"]])


@pytest.mark.parametrize(
    "text, message",
    [
        ("vft/cube 0.1 0.2 0.3 0.5 0.0 0.02 0 0\n", ":1: expected 10 columns"),
        ("vft/cube 0.1 0.2 0.3 0.5 0.0 0.02 0 0 0\nbanana 1 1 1 0.5 0 0 0 0 0\n", ":2: unknown object 'banana'"),
        ("vft/cube 0.1 0.2 x 0.5 0.0 0.02 0 0 0\n", ":1: columns 2-10 must be numbers"),
        ("vft/cube 0.1 0.2 3 0.5 0.0 0.02 0 0 0\n", ":1: colour must be in [0, 1]"),
        ("# only a comment\n", "no objects"),
        ("# target 5\nvft/cube 0.1 0.2 0.3 0.5 0.0 0.02 0 0 0\n", "target object 5 is missing"),
    ],
)
def test_malformed_scene_files(tmp_path, tiny_world, text, message):
    p = tmp_path / "bad.txt"
    p.write_text(text)
    with pytest.raises(scenes.SceneFileError, match=re.escape(message)) as e:
        scenes.load_scene(tiny_world, str(p))
    assert str(p) in str(e.value)


@pytest.mark.parametrize("pool, name, index", [("vft", "vft-hard", 0), ("dipn", "dipn-hard", 4)])
def test_own_format_round_trip(tmp_path, pool, name, index):
    """Our format keeps poses exactly, also of objects on a side or on an end (DIPN new-05)."""
    w = make_world(pool)
    sc = scenes.load_scene(w, scenes.scene_set_files(name)[index])
    p = tmp_path / "mine.txt"
    scenes.write_scene_file(str(p), w, sc)
    back = scenes.load_scene(w, str(p))
    act = np.asarray(sc.active)
    np.testing.assert_array_equal(np.asarray(back.active), act)
    np.testing.assert_allclose(np.asarray(back.pos_m)[act], np.asarray(sc.pos_m)[act], atol=1e-5)
    dots = np.abs(np.sum(np.asarray(back.quat)[act] * np.asarray(sc.quat)[act], -1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-6)
    assert int(back.target) == int(sc.target)
    if name == "dipn-hard":
        assert (np.abs(np.asarray(sc.quat)[act][:, 1:3]).max(1) > 0.5).any()  # some lie on a side


def test_generators_fit_the_workspace(tiny_world):
    import jax

    w = make_world("vft-10")
    for k in range(3):
        drop = scenes.random_drop_scene(jax.random.key(k), w, 6)
        assert int(drop.active.sum()) == 6
        xy = np.asarray(drop.pos_m)[np.asarray(drop.active), :2]
        assert (xy[:, 0] >= 0.376).all() and (xy[:, 0] <= 0.624).all()
        packed = scenes.packed_scene(jax.random.key(k), w, 5)
        act = np.asarray(packed.active)
        assert act.sum() >= 3
        pxy = np.asarray(packed.pos_m)[act, :2]
        # packed: every object has a neighbour within its size + a few mm (edge to edge)
        d = np.linalg.norm(pxy[:, None] - pxy[None], axis=-1) + np.eye(len(pxy))
        assert (d.min(1) < 0.11).all()


def test_footprint_overlaps_hand_made():
    """Two 45 mm cubes 30 mm apart overlap on a 15 x 45 mm strip; a third far away on nothing."""
    from conftest import place

    world = make_world("tiny")
    sc = place(world, [("vft/cube", 0.50, 0.00, 0.0), ("vft/cube", 0.53, 0.00, 0.0), ("vft/rect", 0.40, 0.15, 0.0)])
    area = scenes.footprint_overlaps_m2(world, sc)
    active = np.flatnonzero(np.asarray(sc.active))
    got = sorted(area[active])
    assert got[0] == 0.0
    np.testing.assert_allclose(got[1:], [0.015 * 0.045] * 2, rtol=0.1)
    assert np.all(area[~np.asarray(sc.active)] == 0)


def _rotation(quat) -> np.ndarray:
    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, np.asarray(quat, np.float64))
    return r.reshape(3, 3)


def _lowest_points_m(world, sc) -> dict:
    """Active slot -> height of its lowest vertex (m)."""
    out = {}
    for i in np.flatnonzero(np.asarray(sc.active)):
        v = np.concatenate([p.vertices() for p in objlib.get(world.slot_names[i]).pieces])
        out[int(i)] = float((v @ _rotation(sc.quat[i]).T)[:, 2].min() + float(sc.pos_m[i, 2]))
    return out


def test_coppelia_scenes_rest_on_the_table_without_overlaps():
    """DIPN/VPG/go-PG files: objects side by side do not overlap seen from above, and every object
    rests on the table unless it lies on another; only those files may overlap (at most 30 cm^2)."""
    w = make_world("dipn")
    raised = []
    for name in ("dipn-hard", "vpg-hard", "gopg"):
        for f in scenes.scene_set_files(name):
            sc = scenes.load_scene(w, f)
            lows = _lowest_points_m(w, sc)
            assert min(lows.values()) >= 0.0, (f, lows)
            overlap_cm2 = scenes.footprint_overlaps_m2(w, sc, pixel_size_m=0.002).sum() / 2 * 1e4
            on_others = [i for i, z in lows.items() if z > 0.003]
            if on_others:
                raised.append(os.path.basename(f))
                assert overlap_cm2 < 30, (f, overlap_cm2)
            else:
                assert overlap_cm2 < 1.5, (f, overlap_cm2)
    # new-06: two triangles lean on each other; new-09, VPG 09 = go-PG 08: a cylinder lies on an arch
    assert sorted(raised) == ["new-06-obj-3.txt", "new-09-obj-5.txt", "test-10-obj-08.txt", "test-10-obj-09.txt"]


def test_gopg_case_00_arches_enclose_the_cylinder():
    """go-PG case 00 (VFT's simple case 01 re-makes it): the two arches face each other across
    the cylinder."""
    w = make_world("dipn")
    sc = scenes.load_scene(w, scenes.scene_set_files("gopg")[0])
    names = {int(i): w.slot_names[i] for i in np.flatnonzero(np.asarray(sc.active))}
    arches = [i for i, n in names.items() if n == "dipn/concave"]
    (cyl,) = [i for i, n in names.items() if n == "dipn/cylinder"]
    assert len(arches) == 2
    pos = np.asarray(sc.pos_m)
    a, b = arches
    for me, other in ((a, b), (b, a)):
        opening = _rotation(sc.quat[me])[:, 1]  # notch on body +y
        towards = (pos[other] - pos[me])[:2] / np.linalg.norm((pos[other] - pos[me])[:2])
        assert opening[:2] @ towards > 0.95
    assert np.linalg.norm(pos[cyl, :2] - (pos[a, :2] + pos[b, :2]) / 2) < 0.005


def test_coppelia_mesh_set_from_path_or_content(tmp_path):
    """Outside a ``dipn`` folder the mesh set follows the content; ``frame`` overrides it."""
    import shutil

    src = scenes.scene_set_files("dipn-hard")[1]  # new-01: flat rects, only DIPN's frames fit
    copy = tmp_path / "mine.txt"
    shutil.copy(src, copy)
    a, _ = scenes.parse_scene_file(src)
    b, _ = scenes.parse_scene_file(str(copy))
    c, _ = scenes.parse_scene_file(str(copy), frame="dipn")
    for x, y, z in zip(a, b, c):
        assert abs(abs(x["quat"] @ y["quat"]) - 1) < 1e-9 and abs(abs(x["quat"] @ z["quat"]) - 1) < 1e-9
    v, _ = scenes.parse_scene_file(str(copy), frame="vpg")
    assert any(abs(abs(x["quat"] @ y["quat"]) - 1) > 1e-3 for x, y in zip(a, v))
    with pytest.raises(scenes.SceneFileError, match="unknown frame 'pybullet'"):
        scenes.parse_scene_file(src, frame="pybullet")


def test_shape_to_body_is_what_the_files_fit():
    """scenes.SHAPE_TO_BODY gives the same footprints as a fresh fit (mjx_clutter.shape_frames)."""
    from mjx_clutter import shape_frames

    for mesh_set in shape_frames.SETS:
        files = shape_frames.load_set(mesh_set)
        choice, per_file = shape_frames.fit(files)
        table = {name: np.asarray(scenes.SHAPE_TO_BODY[mesh_set].get(name, np.eye(3)), float) for name in choice}
        assert shape_frames.overlap_cm2(files, table) == per_file
        assert sum(per_file) < 50


def test_rendering_and_dataset_training_need_no_mujoco():
    """The world compiles its MuJoCo models on first use: a GPU machine that only trains on carried
    datasets renders their observations without MuJoCo installed."""
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['mujoco'] = None\n"  # any `import mujoco` now raises ImportError
        "import numpy as np\n"
        "from mjx_clutter import render\n"
        "from mjx_clutter.world import make_world\n"
        "import nets.training, train\n"
        "w = make_world('vft-10')\n"
        "q = np.zeros((w.num_slots, 7), np.float32); q[:, 3] = 1; q[:, 2] = w.half_height_m\n"
        "q[:, 0] = 0.5 + np.linspace(-0.2, 0.2, w.num_slots)\n"
        "obs = render.render_qpos(w, q, np.ones(w.num_slots, bool), np.zeros((w.num_slots, 3), np.float32))\n"
        "assert len(np.unique(np.asarray(obs.seg))) > w.num_slots // 2, np.unique(np.asarray(obs.seg))\n"
        "print(repr(w))\n"
    )
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=root, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "World(" in r.stdout
    r = subprocess.run([sys.executable, "-c", "import sys; sys.modules['mujoco'] = None\n"
                        "from mjx_clutter.world import make_world\nmake_world('vft-10').push_model"],
                       capture_output=True, text=True, cwd=root, timeout=300)
    assert r.returncode != 0 and "import of mujoco halted" in r.stderr  # the models themselves do need it
