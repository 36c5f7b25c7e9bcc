"""Grasp datasets without their images, for moving them; the images are rendered again on arrival.

A grasp sample's ``depth`` and ``seg`` (150 KB of its ~150.5 KB) are ``render.observe`` of the
state it was taken in, which the sample keeps: ``qpos_before``, ``active`` and ``colour`` in the
dataset's world (its pool). :func:`strip` writes a copy without the two images (about 0.5 KB a
sample, so 30,000 grasps fit in 15 MB); :func:`restore` renders them again, in batches on the
default JAX device, and writes a full dataset. The stripped manifest keeps every image file's
SHA-256, so a restore says how many shards came back bit-identical. The restored images are the
renderer's, computed outside the datagen program, so a ray that grazes an object's edge can land the
other way: on the 2-core CPU 2 of 4 shards of 256 mixed grasps matched bit for bit, and the other two
differed in one pixel each (of 12.8 M). A GPU's arithmetic may differ a little more::

    python -m mjx_clutter.dataset_images strip data/grasp data/grasp_small
    python -m mjx_clutter.dataset_images restore data/grasp_small data/grasp_full --batch 256

A restore that is stopped keeps its finished shards (listed in ``.restore-progress.json``) and the
same command goes on from there; the manifest is written last, so a half-restored folder is never
read as a dataset. Neither copy can be extended by ``datagen`` (a part's resume point is not its own).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import time

import numpy as np

from mjx_clutter import dataset as ds

IMAGE_FIELDS = ("depth", "seg")
STRIPPED_KEY = "images_stripped"  # manifest key of a stripped dataset
RESTORED_KEY = "images_restored"  # and of a restored one
PROGRESS = ".restore-progress.json"


def is_stripped(manifest: dict) -> bool:
    return STRIPPED_KEY in manifest


def restore_hint(folder: str) -> str:
    return (f"{folder} is a grasp dataset without its images (made by `python -m mjx_clutter.dataset_images "
            f"strip`); render them first: python -m mjx_clutter.dataset_images restore {folder} <out folder>")


def _check_out(src: str, dst: str) -> None:
    if os.path.abspath(src) == os.path.abspath(dst):
        raise ds.DatasetError(f"{dst}: the output folder must differ from the input folder")
    if os.path.exists(os.path.join(dst, ds.MANIFEST)):
        raise ds.DatasetError(f"{dst}: already holds a dataset (choose a new folder)")


def _shard_index(folder: str, entry: dict) -> int:
    """The index in a shard's name (``shard-00012`` -> 12), so a copy keeps the names."""
    name = entry.get("name", "")
    if not (name.startswith("shard-") and name[6:].isdigit()):
        raise ds.DatasetError(f"{folder}: shard name {name!r} is not shard-NNNNN")
    return int(name[6:])


def strip(src: str, dst: str, verify: bool = True, shards: slice = slice(None)) -> dict:
    """Copy the grasp dataset ``src`` to ``dst`` without ``depth`` and ``seg``. Returns the new manifest.

    ``verify``: check every source file's checksum first, so a stripped copy never hides a corrupt
    source image behind a recorded hash. ``shards``: only these of the source's shards (a slice of
    its list), e.g. to move a large dataset in parts that are restored one by one.
    """
    m = ds.read_manifest(src)
    if m.get("kind") != "grasp":
        raise ds.DatasetError(f"{src}: holds {m.get('kind')!r} samples; only grasp datasets carry images to strip")
    if is_stripped(m):
        raise ds.DatasetError(f"{src}: already stripped")
    _check_out(src, dst)
    picked = m["shards"][shards]
    if not picked:
        raise ds.DatasetError(f"{src}: no shards in {shards.start}:{shards.stop} (it has {len(m['shards'])})")
    os.makedirs(dst, exist_ok=True)
    out_shards, images = [], {}
    for entry in picked:
        arrays = ds.open_shard(src, entry, verify=verify)
        missing = [k for k in IMAGE_FIELDS + ("qpos_before", "active", "colour") if k not in arrays]
        if missing:
            raise ds.DatasetError(f"{src}/{entry['name']}: fields {missing} missing; not a datagen grasp shard")
        kept = {k: np.asarray(v) for k, v in arrays.items() if k not in IMAGE_FIELDS}
        new = ds.write_shard(dst, _shard_index(src, entry), kept)
        new["first"] = entry.get("first")
        out_shards.append(new)
        images[entry["name"]] = {k: entry["files"][k] for k in IMAGE_FIELDS}
    out = copy.deepcopy(m)
    out["shards"] = out_shards
    out["complete"] = m.get("complete", False) and len(picked) == len(m["shards"])
    out[STRIPPED_KEY] = dict(fields=list(IMAGE_FIELDS), files=images, source=os.path.abspath(src))
    ds.write_json_atomic(os.path.join(dst, ds.MANIFEST), out)
    return out


def _renderer(manifest: dict):
    """jit(vmap) of what ``render.observe`` renders (``render.render_qpos``) in the dataset's world:
    (qpos [B, O, 7], active [B, O], colour [B, O, 3]) -> (depth float16 [B, H, W], seg uint8 [B, H, W])."""
    import jax

    from mjx_clutter import render
    from mjx_clutter.world import dataset_world

    world = dataset_world(manifest)

    def one(q, active, colour):
        obs = render.render_qpos(world, q, active, colour)
        return obs.depth.astype(np.float16), obs.seg.astype(np.uint8)

    return jax.jit(jax.vmap(one)), world


def restore(src: str, dst: str, batch: int = 128, progress: bool = True, renderers: dict | None = None,
            deadline: float | None = None) -> dict | None:
    """Render ``depth`` and ``seg`` of the stripped dataset ``src`` again into a full dataset ``dst``.

    Returns the new manifest; its ``images_restored`` says how many shards match the original
    images' checksums. renderers: a dict shared by several restores, so datasets of one world
    compile their renderer once. deadline (``time.perf_counter()`` seconds): stop before the next
    shard once it has passed and return None; the finished shards stay and the same call goes on.
    """
    import jax

    from mjx_clutter import geometry

    m = ds.read_manifest(src)
    if not is_stripped(m):
        raise ds.DatasetError(f"{src}: has its images already (not made by `dataset_images strip`)")
    _check_out(src, dst)
    if batch < 1:
        raise ValueError(f"--batch must be at least 1, got {batch}")
    info = m[STRIPPED_KEY]
    for name, files in info["files"].items():
        for k in IMAGE_FIELDS:
            if files[k]["shape"] != [geometry.IMAGE_SIZE, geometry.IMAGE_SIZE]:
                raise ds.DatasetError(f"{src}/{name}: {k} was {files[k]['shape']}; this renderer makes "
                                      f"{geometry.IMAGE_SIZE} x {geometry.IMAGE_SIZE} images")
    os.makedirs(dst, exist_ok=True)
    prog_path = os.path.join(dst, PROGRESS)
    done: dict = {}
    if os.path.exists(prog_path):
        with open(prog_path) as f:
            prev = json.load(f)
        if prev.get("source_manifest") != m["shards"]:
            raise ds.DatasetError(f"{dst}: a restore of another dataset was started here; choose a new folder")
        done = prev["done"]
    renderers = {} if renderers is None else renderers
    key = json.dumps([m["config"].get("pool"), m.get("pool"), m["config"].get("physics")], sort_keys=True)
    if key not in renderers:
        renderers[key] = _renderer(m)
    render_batch, world = renderers[key]
    t0, n_samples, identical = time.perf_counter(), 0, 0
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=sum(e["count"] for e in m["shards"]), unit="sample", desc="render", file=sys.stderr)
    shards = []
    for entry in m["shards"]:
        name = entry["name"]
        if name in done and os.path.isdir(os.path.join(dst, name)):
            shards.append(done[name]["entry"])
            identical += done[name]["identical"]
            if bar is not None:
                bar.update(entry["count"])
            continue
        if deadline is not None and time.perf_counter() > deadline:
            if bar is not None:
                bar.close()
            return None
        arrays = {k: np.asarray(v) for k, v in ds.open_shard(src, entry, verify=True).items()}
        if arrays["qpos_before"].shape[1] != world.num_slots:
            raise ds.DatasetError(f"{src}/{name}: {arrays['qpos_before'].shape[1]} slots, the pool has "
                                  f"{world.num_slots}")
        depth, seg = [], []
        n = entry["count"]
        for s in range(0, n, batch):
            sl = slice(s, min(s + batch, n))
            pad = batch - (sl.stop - sl.start)  # one compiled shape: pad the last batch
            args = [np.concatenate([arrays[k][sl], np.repeat(arrays[k][sl][-1:], pad, 0)]) if pad else arrays[k][sl]
                    for k in ("qpos_before", "active", "colour")]
            d, g = jax.device_get(render_batch(*args))
            depth.append(d[: sl.stop - sl.start])
            seg.append(g[: sl.stop - sl.start])
            if bar is not None:
                bar.update(sl.stop - sl.start)
        arrays["depth"], arrays["seg"] = np.concatenate(depth), np.concatenate(seg)
        new = ds.write_shard(dst, _shard_index(src, entry), arrays)
        new["first"] = entry.get("first")
        same = all(new["files"][k]["sha256"] == info["files"][name][k]["sha256"] for k in IMAGE_FIELDS)
        identical += int(same)
        n_samples += n
        shards.append(new)
        done[name] = dict(entry=new, identical=int(same))
        ds.write_json_atomic(prog_path, dict(source_manifest=m["shards"], done=done))
    if bar is not None:
        bar.close()
    out = copy.deepcopy(m)
    del out[STRIPPED_KEY]
    out["shards"] = shards
    seconds = time.perf_counter() - t0
    out[RESTORED_KEY] = dict(shards=len(shards), identical_shards=identical, from_folder=os.path.abspath(src),
                                  device=str(jax.devices()[0].platform), seconds=round(seconds, 1),
                                  samples_per_s=round(n_samples / seconds, 1) if n_samples else None)
    ds.write_json_atomic(os.path.join(dst, ds.MANIFEST), out)
    os.remove(prog_path)
    return out


def restored_line(dst: str, manifest: dict) -> str:
    """What a restore of ``dst`` (its new ``manifest``) prints: grasps, identical shards, rate."""
    r = manifest[RESTORED_KEY]
    return (f"{dst}: {sum(e['count'] for e in manifest['shards'])} grasps with images; {r['identical_shards']} of "
            f"{r['shards']} shards identical to the originals; {r['samples_per_s']} samples/s on {r['device']}")


def restore_parts(parts: list[str], dst_prefix: str, batch: int = 128, seconds: float | None = None,
                  progress: bool = True) -> list[str]:
    """``restore`` each stripped folder of ``parts`` into ``dst_prefix + basename(part)``, in one
    program (one renderer per world), until ``seconds`` have passed (None: all of them).

    Returns the folders restored whole, in the order of ``parts``; a part the time cut short keeps
    its finished shards, and the same call goes on from there.
    """
    renderers: dict = {}
    deadline = None if seconds is None else time.perf_counter() + seconds
    whole = []
    for part in parts:
        dst = dst_prefix + os.path.basename(os.path.normpath(part))
        if os.path.exists(os.path.join(dst, ds.MANIFEST)) and RESTORED_KEY in ds.read_manifest(dst):
            whole.append(dst)  # restored by an earlier call
            continue
        m = restore(part, dst, batch=batch, progress=progress, renderers=renderers, deadline=deadline)
        if m is None:
            print(f"{dst}: cut short by the time limit ({seconds} s); the same command goes on from there")
            break
        print(restored_line(dst, m), flush=True)
        whole.append(dst)
    return whole


def _parse_slice(text: str) -> slice:
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        return slice(*(int(p) if p.strip() else None for p in parts))
    except ValueError:
        raise SystemExit(f"error: --shards {text!r} is not START:STOP (e.g. 0:16 or 16:)") from None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mjx_clutter.dataset_images", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("strip", help="copy a grasp dataset without depth and seg")
    s.add_argument("src")
    s.add_argument("dst")
    s.add_argument("--no-verify", action="store_true", help="skip checking the source checksums")
    s.add_argument("--shards", default=":", metavar="START:STOP",
                   help="only these of the source's shards, as a Python slice of their list (default all)")
    r = sub.add_parser("restore", help="render depth and seg of a stripped dataset again")
    r.add_argument("src")
    r.add_argument("dst")
    r.add_argument("--batch", type=int, default=128, help="samples rendered at once (default 128)")
    r.add_argument("--no-progress", action="store_true")
    rp = sub.add_parser("restore-parts", help="restore several stripped folders in one program, within a time limit")
    rp.add_argument("parts", nargs="+", help="stripped folders (e.g. the parts of `strip --shards`)")
    rp.add_argument("--into", required=True, metavar="PREFIX",
                    help="each part PART is restored into PREFIX + its folder name (e.g. data/grasp_)")
    rp.add_argument("--seconds", type=float, default=None, help="stop before the next shard after this long")
    rp.add_argument("--batch", type=int, default=128, help="samples rendered at once (default 128)")
    rp.add_argument("--list", metavar="FILE", help="write the folders restored whole to FILE, one per line")
    rp.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    try:
        if a.cmd == "strip":
            m = strip(a.src, a.dst, verify=not a.no_verify, shards=_parse_slice(a.shards))
            size = sum(f["bytes"] for e in m["shards"] for f in e["files"].values())
            n = sum(e["count"] for e in m["shards"])
            print(f"{a.dst}: {n} grasps without images, {size / 2**20:.1f} MiB")
        elif a.cmd == "restore-parts":
            whole = restore_parts(a.parts, a.into, batch=a.batch, seconds=a.seconds, progress=not a.no_progress)
            print(f"{len(whole)} of {len(a.parts)} parts restored whole")
            if a.list:
                with open(a.list, "w") as f:
                    f.write("".join(w + "\n" for w in whole))
            if not whole:
                return 1
        else:
            m = restore(a.src, a.dst, batch=a.batch, progress=not a.no_progress)
            print(restored_line(a.dst, m))
    except ds.DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
