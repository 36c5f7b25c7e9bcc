"""GN: the fully convolutional grasp network of VPG / DIPN / VFT, 16 rotations in one batch.

Input: an ``Obs`` (colour uint8 [H, W, 3], depth float32 metres [H, W]). The heightmaps are
zero-padded to P x P (224 -> 320), rotated to each of R = 16 canonical frames, stacked into the
batch, run through ResNet + FPN(stride 4) + head, rotated back and cropped:
``grasp_q_map -> [R, H, W]``.

Rotation convention. GN rotation k is the grasp whose jaws close along ``theta_k = k * 2pi / R``
(k * 22.5 deg for R = 16, from +x towards +y, ``mjx_clutter.types.GraspAction``); k and k + R/2
are the same grasp. Rotation k turns the scene by ``phi_k = pi/2 - theta_k`` so that, in the
network's frame, the jaws always close along +col: the gripper-shaped head kernels (13 x 63:
13 rows across the fingers, 63 cols along the closing direction) and the post-processing
footprints of ``target_grasp_q`` are VFT's, verbatim.

Output: a sigmoid-free regression of grasp success (target 1 = success, 0 = failure), as the
originals (``SmoothL1`` on the raw output; no logit). Values are roughly in [0, 1] after training.

Deviations from the reference, all deliberate: the head's BatchNorm (the only real BN in the
originals) is GroupNorm (``head_norm``), so the net has no mutable state and is batch-independent;
the 1-channel layers of the head (the FCN head's last 1x1 and the gripper convs) are initialised
positive: with torch's random-sign init a 1-channel ReLU chain is dead at init for a good share of
seeds (measured here: 3 of 16 seeds fully or nearly dead, which fits the reference README's
"you may need to restart the training several times"); the unused FPN output levels are not
created.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, Literal

import flax.linen as nn
import jax
import jax.numpy as jnp

from mjx_clutter.types import Obs
from nets import image_ops
from nets.layers import (
    NORM_STATS,
    Conv1Toeplitz,
    FPNLevel0,
    MaybeNorm,
    Norm,
    ResNet,
    StemImpl,
    alive_init,
    conv,
    upsample2,
)

# VFT's heightmap normalisation (vft:constants.py:73-76). Colour is /255 first; depth in metres.
VFT_COLOUR_MEAN = (0.0241, 0.0213, 0.0165)
VFT_COLOUR_STD = (0.1122, 0.0988, 0.0819)
VFT_DEPTH_MEAN = 0.0019
VFT_DEPTH_STD = 0.0091


@dataclasses.dataclass(frozen=True)
class GNConfig:
    """Static GN configuration (hashable; one compile per config).

    image_size / padded_size: heightmap side and the padded side the rotations run at (pixels);
        padded_size must be a multiple of 32 and >= image_size; >= image_size * sqrt(2) keeps the
        rotated corners (smaller pads, as in the test configs, clip them).
    num_rotations: R, grasp angles k * 2pi / R (22.5 deg steps for 16).
    block / stage_sizes / stage_features / stem_features: the ResNet backbone (4 input channels).
    fpn_features: FPN width; head_features: (inter1, out1, inter2) of the two FCN heads
        (reference: fpn/2 = 128, 64, 32).
    gripper_kernel: (rows across the fingers, cols along the jaws) of the two large convs, or
        None to drop them; gripper_channels: their width (reference: 1).
    gripper_impl: how a one-channel gripper conv is computed, same parameters and result:
        "matmul" (``nets.layers.toeplitz_conv1``, on matrix units) or "conv" (direct).
    stem_impl: how the backbone's 7x7 stride-2 stem conv is computed, same parameters and result:
        "conv" (direct) or "space_to_depth" (``nets.layers.space_to_depth_conv7s2``: a 4x4 conv on
        4x the channels, for matrix units).
    backbone_norm / head_norm: "none" (reference backbone: frozen BN == identity) or "group".
    input_interp / output_interp: resampling of the rotated input (reference: nearest) and of the
        rotated-back output.
    dtype: compute dtype ("float32" or "bfloat16"); parameters stay float32.
    twin_mean: score each grasp as the mean of the net's outputs at rotations k and k + R/2 (the
        same parallel-jaw grasp, seen turned by 180 deg) in ``grasp_q_map`` and
        ``executed_grasp_value``; training still fits both outputs to the label. Off: rotation k
        alone (the originals).
    """

    image_size: int = 224  # GN heightmap side (px of 2 mm); training needs 224
    padded_size: int = 320  # side the heightmap is zero-padded to and rotated at (px; multiple of 32)
    num_rotations: int = 16  # grasp rotations R: jaw angles k * 360 / R deg (16: 22.5 deg steps)
    block: Literal["basic", "bottleneck"] = "basic"  # ResNet block of the GN backbone
    stage_sizes: tuple[int, ...] = (2, 2, 2, 2)  # GN backbone: blocks per stage (4 stages, C2..C5)
    stage_features: tuple[int, ...] = (32, 64, 128, 256)  # GN backbone: width per stage (bottleneck: x4)
    stem_features: int = 32  # GN backbone: width of the 7x7 stride-2 stem conv
    fpn_features: int = 128  # FPN width (its stride-4 output level only)
    head_features: tuple[int, int, int] = (64, 64, 32)  # (inter1, out1, inter2) widths of the two FCN heads
    gripper_kernel: tuple[int, int] | None = (13, 63)  # (rows, cols) px of the two gripper convs; None = none
    gripper_channels: int = 1  # width of the gripper convs (reference: 1)
    gripper_impl: Literal["matmul", "conv"] = "matmul"  # 1-channel gripper convs: Toeplitz matmul or conv
    backbone_norm: Norm = "none"  # GN backbone norm: "none" (reference: frozen BN) or GroupNorm
    head_norm: Norm = "group"  # GN head norm: GroupNorm (for the reference's BatchNorm) or "none"
    input_interp: Literal["nearest", "bilinear"] = "nearest"  # resampling of the rotated input
    output_interp: Literal["nearest", "bilinear"] = "bilinear"  # resampling of the rotated-back output
    colour_mean: tuple[float, float, float] = VFT_COLOUR_MEAN  # GN input: RGB mean (of colour / 255)
    colour_std: tuple[float, float, float] = VFT_COLOUR_STD  # GN input: RGB std (of colour / 255)
    depth_mean: float = VFT_DEPTH_MEAN  # GN input: depth mean (m)
    depth_std: float = VFT_DEPTH_STD  # GN input: depth std (m)
    dtype: str = "float32"  # GN compute dtype ("float32" or "bfloat16"); parameters stay float32
    twin_mean: bool = False  # score a grasp as the mean of rotations k and k + R/2 (the same grasp)
    stem_impl: StemImpl = "conv"  # backbone's 7x7/2 stem: "conv" or "space_to_depth" (same weights and result)

    def __post_init__(self):
        if self.padded_size % 32 or self.padded_size < self.image_size or (
                self.padded_size - self.image_size) % 2:
            raise ValueError(
                f"GNConfig.padded_size={self.padded_size} must be a multiple of 32, >= image_size="
                f"{self.image_size}, and differ from it by an even number of pixels")
        if len(self.stage_sizes) != 4 or len(self.stage_features) != 4:
            raise ValueError("GNConfig.stage_sizes and stage_features need 4 entries (C2..C5)")
        if self.num_rotations < 1:
            raise ValueError("GNConfig.num_rotations must be >= 1")
        if self.twin_mean and self.num_rotations % 2:
            raise ValueError(f"GNConfig.twin_mean needs an even num_rotations (k and k + R/2), got "
                             f"{self.num_rotations}")
        if self.stem_impl not in ("conv", "space_to_depth"):
            raise ValueError(f"GNConfig.stem_impl must be 'conv' or 'space_to_depth', got {self.stem_impl!r}")
        if self.gripper_impl not in ("matmul", "conv"):
            raise ValueError(f"GNConfig.gripper_impl must be 'matmul' or 'conv', got {self.gripper_impl!r}")
        jnp.dtype(self.dtype)  # raises on an unknown dtype name

    @property
    def pad(self) -> int:
        return (self.padded_size - self.image_size) // 2

    @classmethod
    def paper(cls, **kw) -> GNConfig:
        """The reference sizes: "resnet18" = Bottleneck [2,2,2,2] (C2..C5 = 256..2048), FPN 256,
        heads 256->128->64 and 64->32->1, gripper convs 13x63 (VFT). ~15.9 M params, ~61 MiB."""
        base = dict(block="bottleneck", stage_sizes=(2, 2, 2, 2), stage_features=(64, 128, 256, 512),
                    stem_features=64, fpn_features=256, head_features=(128, 64, 32))
        return cls(**{**base, **kw})

    @classmethod
    def tiny(cls, **kw) -> GNConfig:
        """CPU-test size: 40 px images padded to 64, widths 8-32, 3 x 9 gripper kernel."""
        base = dict(image_size=40, padded_size=64, stage_sizes=(1, 1, 1, 1),
                    stage_features=(8, 8, 16, 16), stem_features=8, fpn_features=16,
                    head_features=(8, 8, 4), gripper_kernel=(3, 9))
        return cls(**{**base, **kw})


def grasp_angles(num_rotations: int = 16) -> jax.Array:
    """[R] jaw-closing direction theta_k = k * 2pi / R of each rotation (radians, +x towards +y)."""
    return jnp.arange(num_rotations, dtype=jnp.float32) * (2 * jnp.pi / num_rotations)


def rotation_angles(num_rotations: int = 16) -> jax.Array:
    """[R] scene rotation phi_k = pi/2 - theta_k that brings grasp k's jaw axis onto +col."""
    return jnp.pi / 2 - grasp_angles(num_rotations)


def _positive_scalar_init(key, shape, dtype=jnp.float32):
    """Init for 1x1 convs of a 1-channel chain: identity-like positive weights (never dead)."""
    del key
    fan_in = math.prod(shape[:-1])
    return jnp.full(shape, 1.0 / fan_in, dtype)


class GraspNet(nn.Module):
    """FCN on rotated, normalised, padded heightmaps: [N, P, P, 4] -> [N, P, P] (rotated frame)."""

    config: GNConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg = self.config
        dt = jnp.dtype(cfg.dtype)
        x = x.astype(dt)
        feats = ResNet(cfg.stage_sizes, cfg.stage_features, cfg.stem_features, cfg.block,
                       cfg.backbone_norm, dt, cfg.stem_impl, name="backbone")(x)
        y = FPNLevel0(cfg.fpn_features, dt, name="fpn")(feats)
        i1, o1, i2 = cfg.head_features
        # FCNHead(fpn -> o1, last=False): 3x3 (no bias), norm, ReLU, 1x1, norm, ReLU
        # the norms' cells (recorded by frame_norm_stats(cells=True)): 32 input px, the backbone's stride
        y = nn.relu(MaybeNorm(cfg.head_norm, dt, 8)(conv(i1, 3, dtype=dt, name="head1_conv3")(y)))
        y = nn.relu(MaybeNorm(cfg.head_norm, dt, 8)(conv(o1, 1, bias=True, dtype=dt, name="head1_conv1")(y)))
        y = upsample2(y)  # stride 4 -> 2
        # FCNHead(o1 -> 1, last=False); the 1-channel BatchNorm of the reference becomes a bias.
        y = nn.relu(MaybeNorm(cfg.head_norm, dt, 16)(conv(i2, 3, dtype=dt, name="head2_conv3")(y)))
        y = nn.relu(conv(1, 1, bias=True, dtype=dt, name="head2_conv1", kernel_init=alive_init)(y))
        y = upsample2(y)  # stride 2 -> 1
        if cfg.gripper_kernel is not None:
            g = cfg.gripper_channels
            for name in ("grip0", "grip1"):
                if g == 1 and cfg.gripper_impl == "matmul":
                    layer = Conv1Toeplitz(cfg.gripper_kernel, dt, alive_init, name=name)
                else:
                    layer = conv(g, cfg.gripper_kernel, dtype=dt, name=name, kernel_init=alive_init)
                y = nn.relu(layer(y))
            y = nn.relu(conv(g, 1, bias=True, dtype=dt, name="grip_fc0",
                             kernel_init=_positive_scalar_init)(y))
            y = conv(1, 1, bias=True, dtype=dt, name="grip_fc1", kernel_init=_positive_scalar_init)(y)
        return y[..., 0].astype(jnp.float32)


def init_gn(key: jax.Array, config: GNConfig = GNConfig()) -> Any:
    """Random GN parameters (a params pytree) for ``config``."""
    p = config.padded_size
    x = jax.ShapeDtypeStruct((1, p, p, 4), jnp.float32)
    return jax.jit(lambda k: GraspNet(config).init(k, jnp.zeros(x.shape, x.dtype))["params"])(key)


def abstract_gn_params(config: GNConfig = GNConfig()) -> Any:
    """ShapeDtypeStruct pytree of GN parameters, without allocating them."""
    return jax.eval_shape(lambda: init_gn(jax.random.key(0), config))


def _raw_padded(obs: Obs, config: GNConfig) -> jax.Array:
    """[P, P, 4] raw (colour 0..1, depth metres) heightmaps, zero (= empty table) padded."""
    if obs.depth.shape[-2:] != (config.image_size, config.image_size):
        raise ValueError(f"GN expects {config.image_size}x{config.image_size} heightmaps, got "
                         f"{obs.depth.shape} (set GNConfig.image_size)")
    x = jnp.concatenate([obs.colour.astype(jnp.float32) / 255.0,
                         obs.depth.astype(jnp.float32)[..., None]], -1)
    return image_ops.pad_image(x, config.pad)


def _normalise(x: jax.Array, config: GNConfig) -> jax.Array:
    mean = image_ops.bcast_last(jnp.asarray(config.colour_mean + (config.depth_mean,), jnp.float32), x)
    std = image_ops.bcast_last(jnp.asarray(config.colour_std + (config.depth_std,), jnp.float32), x)
    return (x - mean) / std


def rotated_inputs(obs: Obs, rotations: jax.Array, config: GNConfig = GNConfig()) -> jax.Array:
    """Network inputs for the given rotation indices [n] -> [n, P, P, 4] (normalised).

    Pixels rotated in from outside the padded square read as empty table.
    """
    x = _raw_padded(obs, config)
    angles = rotation_angles(config.num_rotations)[rotations]
    xr = jax.vmap(lambda a: image_ops.rotate_image(x, a, config.input_interp))(angles)
    return _normalise(xr, config)


def _check_rotation_batch(rotation_batch: int | None) -> None:
    if rotation_batch is not None and rotation_batch < 1:
        raise ValueError(f"rotation_batch must be >= 1 or None, got {rotation_batch}")


def _over_rotations(fn: Callable, xs: Any, num_rotations: int, rotation_batch: int | None) -> Any:
    """``fn`` over the leading [R] axis of ``xs``: one vmap, or ``rotation_batch`` at a time
    (``lax.map``, less activation memory)."""
    _check_rotation_batch(rotation_batch)
    if rotation_batch is None or rotation_batch >= num_rotations:
        return jax.vmap(fn)(xs)
    return jax.lax.map(fn, xs, batch_size=rotation_batch)


def grasp_q_map(params: Any, obs: Obs, *, config: GNConfig = GNConfig(),
                rotation_batch: int | None = None) -> jax.Array:
    """Grasp success map of one observation: [R, H, W] float32, R = config.num_rotations.

    q[k, row, col] scores a grasp centred at pixel (row, col) with jaws closing along k*2pi/R.
    All R rotations go through the network as one batch, or ``rotation_batch`` at a time
    (``lax.map``: the same map, R / rotation_batch times less activation memory; under a vmap
    over B observations each step runs B x rotation_batch passes). vmap over observations for
    [B, R, H, W].
    """
    rotations = jnp.arange(config.num_rotations)
    net = lambda ks: GraspNet(config).apply({"params": params}, rotated_inputs(obs, ks, config))
    _check_rotation_batch(rotation_batch)
    if rotation_batch is None or rotation_batch >= config.num_rotations:
        y = net(rotations)  # [R, P, P]
    else:  # each chunk rotates its own inputs: no [R, P, P, 4] stack
        y = jax.lax.map(lambda k: net(k[None])[0], rotations, batch_size=rotation_batch)
    angles = rotation_angles(config.num_rotations)
    hw = (config.image_size, config.image_size)
    back = lambda m, a: image_ops.unrotate_crop(m, a, config.pad, hw, config.output_interp)
    q = jax.vmap(back)(y, angles)
    if config.twin_mean:  # q[k] and q[k + R/2] score the same grasp at every pixel
        q = 0.5 * (q + jnp.roll(q, config.num_rotations // 2, axis=0))
    return q


def target_window_origin(target: jax.Array, window_px: int) -> jax.Array:
    """[2] int32 image pixel (row, col) of the top-left corner of a ``window_px`` square centred on
    the midpoint of the bounding box of ``target`` [H, W] bool (the window ``target_grasp_q`` and
    ``grasp_q_window`` read)."""
    first, last = image_ops.mask_box_corners(target)
    return (first + last) // 2 - window_px // 2


def paste_window(window: jax.Array, origin: jax.Array, hw: tuple[int, int], fill: float) -> jax.Array:
    """[R, n, n] maps of a window at image pixel ``origin`` [2] -> [R, H, W], ``fill`` elsewhere
    (the parts of the window outside the image are dropped)."""
    num_rot, n = window.shape[0], window.shape[1]
    height, width = hw
    full = jnp.full((num_rot, height + 2 * n, width + 2 * n), fill, window.dtype)
    full = jax.lax.dynamic_update_slice(full, window, (jnp.int32(0), origin[0] + n, origin[1] + n))
    return full[:, n:n + height, n:n + width]


def crop_window(maps: jax.Array, origin: jax.Array, n: int, fill: Any = 0) -> jax.Array:
    """[R, H, W] maps -> their [R, n, n] square at image pixel ``origin`` [2] (``fill`` where the
    square leaves the image): the inverse of ``paste_window`` on the square's in-image pixels."""
    num_rot = maps.shape[0]
    padded = jnp.pad(maps, ((0, 0), (n, n), (n, n)), constant_values=fill)
    return jax.lax.dynamic_slice(padded, (jnp.int32(0), origin[0] + n, origin[1] + n), (num_rot, n, n))


def frame_norm_stats(params: Any, obs: Obs, *, config: GNConfig = GNConfig(),
                     rotation_batch: int | None = None, cells: bool = False) -> Any:
    """The head's GroupNorm statistics in each rotated frame of ``obs``: a pytree of ``mean`` /
    ``var`` arrays [R, 1, G] (``nets.layers.GroupNorm``), for ``grasp_q_window(frame_stats=)``.
    cells: keep, instead, each norm's sums over the frame's 32 px cells (``cell_sum`` /
    ``cell_sum2`` [R, 1, P/32, P/32, G], ``cell_n`` [R, 1]), so that a window is normalised with its own values and
    the frame's outside it. Costs one ``grasp_q_map``; {} when the head has no GroupNorm."""

    def one(k):
        _, v = GraspNet(config).apply({"params": params}, rotated_inputs(obs, k[None], config), mutable=[NORM_STATS])
        keep = ("cell_sum", "cell_sum2", "cell_n") if cells else ("mean", "var")
        return _map_norms(lambda d: {n: d[n] for n in keep}, v.get(NORM_STATS, {}))

    return _over_rotations(one, jnp.arange(config.num_rotations), config.num_rotations, rotation_batch)


def _map_norms(fn: Callable[[dict], dict], tree: Any) -> Any:
    """``fn`` on each GroupNorm's variables dict (the innermost dicts) of a NORM_STATS tree."""
    if isinstance(tree, dict) and tree and all(not isinstance(v, dict) for v in tree.values()):
        return fn(tree)
    return {k: _map_norms(fn, v) for k, v in tree.items()} if isinstance(tree, dict) else tree


def _has_cells(tree: Any) -> bool:
    found = []
    _map_norms(lambda d: found.append("cell_sum" in d) or d, tree)
    return any(found)


def _outside_sums(d: dict, start_px: jax.Array, net_px: int, frame_px: int, margin: int) -> dict:
    """A GroupNorm's frame cell sums ``d`` [1, F, F, G] and a ``net_px`` square at ``start_px`` [2]
    (multiples of 32) -> what its GroupNorm reads in the square: ``own_cells`` [1, n, n] (the
    square's cells ``margin`` cells or more from each of its edges inside the frame: those whose
    values the zeros past the square barely reach) and the frame's sums over every other cell,
    ``out_sum``, ``out_sum2`` [1, G] and ``out_n`` [1]."""
    n = net_px // 32
    r0, c0 = (start_px // 32).astype(jnp.int32)
    idx = jnp.arange(n)

    def keep(i0):  # [n] cells of one axis far enough from the square's edges inside the frame
        lo = jnp.where(i0 > 0, margin, 0)
        hi = jnp.where(i0 + n < frame_px // 32, n - margin, n)
        return (idx >= lo) & (idx < hi)

    own = (keep(r0)[:, None] & keep(c0)[None, :])[None]  # [1, n, n]
    out = {"own_cells": own}
    for name in ("cell_sum", "cell_sum2"):
        cells = d[name]
        inside = jax.lax.dynamic_slice(cells, (0, r0, c0, 0), (cells.shape[0], n, n, cells.shape[3]))
        out[name.replace("cell", "out")] = cells.sum((1, 2)) - (inside * own[..., None]).sum((1, 2))
    total = d["cell_sum"].shape[1] * d["cell_sum"].shape[2]
    out["out_n"] = d["cell_n"] * (total - own.sum((1, 2)))
    return out


def check_window(config: GNConfig, window_px: int, net_px: int, align: int) -> None:
    """Raise ValueError unless ``grasp_q_window`` can run with these sizes (pixels)."""
    p = config.padded_size
    if net_px % 32 or not (window_px * math.sqrt(2.0) <= net_px <= p):
        raise ValueError(f"GN window: net_px={net_px} must be a multiple of 32, at most padded_size={p} "
                         f"and at least window_px * sqrt(2) = {window_px * math.sqrt(2.0):.1f} (window_px={window_px})")
    if align < 1 or align % 2:
        raise ValueError(f"GN window: align={align} must be a positive even number of pixels")


def grasp_q_window(params: Any, obs: Obs, target_slot: jax.Array, *, config: GNConfig = GNConfig(),
                   window_px: int = 64, net_px: int = 160, align: int = 32,
                   frame_stats: Any | None = None, rotation_batch: int | None = None,
                   cell_margin: int = 1) -> jax.Array:
    """``grasp_q_map`` near one target only: [R, H, W], the GN's map in a ``window_px`` square
    around the target's bounding box (``target_window_origin``) and 0 elsewhere: the
    ``grasp_q_window_maps`` square pasted into the image (``paste_window``)."""
    q, origin = grasp_q_window_maps(params, obs, target_slot, config=config, window_px=window_px, net_px=net_px,
                                    align=align, frame_stats=frame_stats, rotation_batch=rotation_batch,
                                    cell_margin=cell_margin)
    return paste_window(q, origin, (config.image_size, config.image_size), 0.0)


def grasp_q_window_maps(params: Any, obs: Obs, target_slot: jax.Array, *, config: GNConfig = GNConfig(),
                        window_px: int = 64, net_px: int = 160, align: int = 32,
                        frame_stats: Any | None = None, rotation_batch: int | None = None,
                        cell_margin: int = 1) -> tuple[jax.Array, jax.Array]:
    """The GN's map in a ``window_px`` square around the target's bounding box: ([R, n, n] maps,
    [2] int32 image pixel of the square's corner, ``target_window_origin``); pixels of the
    square outside the image hold values ``paste_window`` drops.

    Each rotation runs the net on a ``net_px`` square of its rotated frame instead of the whole
    ``padded_size`` frame: (net_px / padded_size)^2 of the work (1/4 at 160 of 320). The square is
    the frame's own pixels (sampled exactly as ``rotated_inputs``), centred where the window's
    centre lands, its corner on the ``align`` grid (32 = the backbone's stride: every conv reads
    the frame's pixel grid) and kept inside the frame. It is an approximation, not the same map:
    the head's GroupNorm takes its statistics over the square instead of the frame, and the
    convs see zeros past the square's edges, so pixels near them differ most. How far the
    best target grasp moves is measured in docs/benchmarks.md ("GN on a window around the
    target"). The square must hold the window turned by 45 deg: net_px >= window_px * sqrt(2).

    frame_stats: ``frame_norm_stats`` of an observation whose frames this one's are close to (the
    search's root, for its imagined children): the head's GroupNorm then normalises each square
    with that frame's statistics instead of the square's own; with ``cells=True`` ones, with the
    statistics of the square's own values in its middle (its cells ``cell_margin`` or more cells
    from its edges inside the frame, which the zeros past those edges barely reach) and that
    frame's everywhere else (exact where the two frames agree outside the middle). None: the
    square's own.
    """
    r, p, pad = config.num_rotations, config.padded_size, config.pad
    check_window(config, window_px, net_px, align)
    target = obs.seg == (jnp.asarray(target_slot, obs.seg.dtype) + 1)
    origin = target_window_origin(target, window_px)
    x = _raw_padded(obs, config)  # [P, P, 4]
    centre = jnp.asarray(image_ops.image_centre(p, p), jnp.float32)
    mid = origin.astype(jnp.float32) + window_px // 2 + pad - centre  # window centre, from the frame's
    out_px = origin.astype(jnp.float32) + pad + image_ops.pixel_grid(window_px, window_px)  # padded px

    def one(angle_stats):
        angle, stats = angle_stats
        at = image_ops.rotate_points(mid, angle) + centre  # where it lands in the rotated frame
        start = jnp.round((at - net_px / 2) / align) * align
        start = jnp.clip(start, 0, p - net_px)
        grid = start + image_ops.pixel_grid(net_px, net_px)
        src = image_ops.rotate_points(grid - centre, -angle) + centre  # as rotate_image
        xin = _normalise(image_ops.sample(x, src, config.input_interp), config)
        if stats is not None and _has_cells(stats):  # the square's own values and the frame's outside it
            stats = _map_norms(lambda d: _outside_sums(d, start, net_px, p, cell_margin), stats)
        variables = {"params": params} if stats is None else {"params": params, NORM_STATS: stats}
        y = GraspNet(config).apply(variables, xin[None])[0]  # [net_px, net_px]
        back = image_ops.rotate_points(out_px - centre, angle) + centre - start  # as unrotate_crop
        return image_ops.sample(y, back, config.output_interp)

    if frame_stats is not None and _has_cells(frame_stats) and align % 32:
        raise ValueError(f"GN window: frame statistics by cells need align a multiple of 32, got {align}")
    q = _over_rotations(one, (rotation_angles(r), frame_stats), r, rotation_batch)
    if config.twin_mean:
        q = 0.5 * (q + jnp.roll(q, r // 2, axis=0))
    return q, origin


def huber(x: jax.Array, delta: float = 1.0) -> jax.Array:
    """torch ``SmoothL1Loss`` (beta = delta): 0.5 x^2 / delta for |x| < delta, else |x| - delta/2."""
    a = jnp.abs(x)
    return jnp.where(a < delta, 0.5 * x * x / delta, a - 0.5 * delta)


def _outputs_at(params: Any, obs: Obs, ks: jax.Array, pixel_rc: jax.Array,
                config: GNConfig) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Rotations ``ks`` [n] only: (inputs [n, P, P, 4], outputs [n, P, P], value at image pixel
    ``pixel_rc`` [n], read where it lands in each rotated frame with ``config.output_interp``)."""
    x = rotated_inputs(obs, ks, config)
    y = GraspNet(config).apply({"params": params}, x)  # [n, P, P]
    angles = rotation_angles(config.num_rotations)[ks]
    p = config.padded_size
    px = jnp.asarray(pixel_rc, jnp.float32)
    src = jax.vmap(lambda a: image_ops.unrotate_points(px, a, config.pad, (p, p)))(angles)  # [n, 2]
    q = jax.vmap(lambda m, s: image_ops.sample(m, s, config.output_interp))(y, src)
    return x, y, q


def _executed_pair(rotation: jax.Array, num_rotations: int) -> jax.Array:
    """[2] int32: the executed rotation k and its twin k + R/2 (the same grasp)."""
    return jnp.stack([rotation, (rotation + num_rotations // 2) % num_rotations]).astype(jnp.int32)


def _executed_outputs(params: Any, obs: Obs, rotation: jax.Array, pixel_rc: jax.Array,
                      config: GNConfig) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``_outputs_at`` for rotations k and k + R/2 only."""
    return _outputs_at(params, obs, _executed_pair(rotation, config.num_rotations), pixel_rc, config)


def executed_grasp_q(params: Any, obs: Obs, rotation: jax.Array, pixel_rc: jax.Array, *,
                     config: GNConfig = GNConfig()) -> jax.Array:
    """Network value at an executed grasp for rotations k and k + R/2: [2].

    Runs only those two rotations (not all R); reads the rotated-frame output where the image
    pixel lands, with ``config.output_interp`` -- the same value ``grasp_q_map`` returns there.
    """
    return _executed_outputs(params, obs, rotation, pixel_rc, config)[2]


def with_twin_mean(config: GNConfig, setting: Literal["auto", "on", "off"]) -> GNConfig:
    """``config`` with ``twin_mean`` set by a command-line setting (auto: as ``config`` has it)."""
    if setting not in ("auto", "on", "off"):
        raise ValueError(f"twin-mean setting must be auto, on or off, got {setting!r}")
    return config if setting == "auto" else dataclasses.replace(config, twin_mean=setting == "on")


def executed_grasp_value(params: Any, obs: Obs, rotation: jax.Array, pixel_rc: jax.Array, *,
                         config: GNConfig = GNConfig()) -> jax.Array:
    """The GN's score of an executed grasp, []: ``grasp_q_map``'s value there (rotation k's
    output, or with ``config.twin_mean`` the mean of k's and k + R/2's)."""
    q = executed_grasp_q(params, obs, rotation, pixel_rc, config=config)
    return q.mean() if config.twin_mean else q[0]


@dataclasses.dataclass(frozen=True)
class FingerCheck:
    """Where the open fingers land, in pixels of 2 mm: cols ``finger_cols`` to each side of the
    grasp centre along the closing direction, rows +- ``finger_rows`` across it. The finger tips
    go ``depth_below_m`` under the centre's surface (at least ``floor_m``), as the grasp
    primitive does. The defaults are this project's gripper (world.py: each finger 1 cm thick
    and 2.2 cm wide, inner gap 8.5 cm when open).

    A grasp whose finger window holds something higher than the tips lands a finger on it and
    fails. The originals teach their GN this with collision negatives (anchors §4, ``get_neg``);
    ``finger_clear_map`` applies the same rule to a map directly.

    A grasp whose closing jaws sweep over nothing (the band between the fingers' inner edges,
    rows +- ``finger_rows``, holds nothing higher than ``min_held_m``) closes on air and fails
    too; ``jaws_hold_map`` is that rule, ``grasp_check_map`` both (0 = no empty-jaws rule).
    """

    finger_rows: int = 5
    finger_cols: tuple[int, int] = (21, 27)
    depth_below_m: float = 0.04
    floor_m: float = 0.005
    min_held_m: float = 0.01

    def __post_init__(self):
        lo, hi = self.finger_cols
        if self.finger_rows < 0 or not 0 <= lo <= hi:
            raise ValueError(f"FingerCheck: finger_rows={self.finger_rows} must be >= 0 and finger_cols="
                             f"{self.finger_cols} an (inner, outer) pair with 0 <= inner <= outer (pixels)")
        if self.min_held_m < 0:
            raise ValueError(f"FingerCheck.min_held_m={self.min_held_m}: a height in metres, >= 0 "
                             "(0 = no empty-jaws rule)")


@dataclasses.dataclass(frozen=True)
class ForegroundConfig:
    """The originals' heuristic grasp map (their GN pre-training labels, anchors §4), pixels.

    In the rotated frame the jaws close along columns. A pixel is graspable when the
    ``centre_px`` window around it lies on an object (depth > ``occupied_m``) and both finger
    windows (``fingers``: VFT's rows +- 7, cols 20..32) hold nothing above the finger tips.
    Graspable pixels are labelled ``value``.
    """

    centre_px: int = 9
    fingers: FingerCheck = FingerCheck(finger_rows=7, finger_cols=(20, 32))
    occupied_m: float = 0.01
    value: float = 0.5


def _fingers_clear(d: jax.Array, check: FingerCheck) -> jax.Array:
    """[H, W] depth (metres, rotated frame: jaws close along columns) -> [H, W] bool: both
    finger windows of ``check`` hold nothing above the finger tips."""
    lo, hi = check.finger_cols
    # centred window maxima, separable (rows, then cols): 2r+1 + (hi-lo+1) compares per pixel
    top = jax.lax.reduce_window(d, -jnp.inf, jax.lax.max, (2 * check.finger_rows + 1, 1), (1, 1), "SAME")
    top = jax.lax.reduce_window(top, -jnp.inf, jax.lax.max, (1, hi - lo + 1), (1, 1), "SAME")
    off = (lo + hi) // 2
    pad = jnp.pad(top, ((0, 0), (off, off)))  # outside the frame: empty table
    left, right = pad[:, : d.shape[1]], pad[:, 2 * off:]
    tip = jnp.maximum(d - check.depth_below_m, check.floor_m)
    return (left <= tip) & (right <= tip)


def foreground_labels(depth: jax.Array, fg: ForegroundConfig = ForegroundConfig()) -> jax.Array:
    """[H, W] depth (metres, rotated frame) -> [H, W] float32 heuristic grasp label (0 or value)."""
    d = depth.astype(jnp.float32)
    c = fg.centre_px
    on = jax.lax.reduce_window((d > fg.occupied_m).astype(jnp.float32), 1.0, jax.lax.min, (c, c), (1, 1), "SAME")
    ok = (on > 0.5) & _fingers_clear(d, fg.fingers)
    return jnp.where(ok, fg.value, 0.0).astype(jnp.float32)


def _per_rotation(img: jax.Array, frame_rule: Callable[[jax.Array], jax.Array], num_rotations: int,
                  padded_size: int) -> jax.Array:
    """[H, W] image -> [R, H, W] bool: ``frame_rule`` ([P, P] rotated image -> [P, P] bool) in each
    rotated frame of ``grasp_q_map`` (pad, rotate by k * 2pi / R, nearest), mapped back."""
    height, width = img.shape
    pad = (padded_size - height) // 2
    x = image_ops.pad_image(img[..., None], pad)

    def one(angle):
        ok = frame_rule(image_ops.rotate_image(x, angle, "nearest")[..., 0])
        return image_ops.unrotate_crop(ok.astype(jnp.float32)[..., None], angle, pad, (height, width),
                                       "nearest")[..., 0]

    return jax.vmap(one)(rotation_angles(num_rotations)) > 0.5


def finger_clear_map(depth: jax.Array, num_rotations: int = 16, padded_size: int = 320,
                     check: FingerCheck = FingerCheck()) -> jax.Array:
    """[H, W] depth (metres) -> [R, H, W] bool: rotation k at pixel (row, col) lands both fingers
    clear of everything (``FingerCheck``), in the frames ``grasp_q_map`` uses (k * 2pi / R)."""
    return _per_rotation(depth.astype(jnp.float32), lambda d: _fingers_clear(d, check), num_rotations, padded_size)


def _over_jaw_band(x: jax.Array, check: FingerCheck, init, op) -> jax.Array:
    """[H, W] (rotated frame: jaws close along columns) -> [H, W]: ``op`` reduced over the band
    the jaws sweep when they close (rows +- ``finger_rows``, cols inside the fingers' inner
    edges), centred on each pixel; separable (rows, then cols)."""
    rows, inner = 2 * check.finger_rows + 1, 2 * (check.finger_cols[0] - 1) + 1
    x = jax.lax.reduce_window(x, init, op, (rows, 1), (1, 1), "SAME")
    return jax.lax.reduce_window(x, init, op, (1, inner), (1, 1), "SAME")


def _jaws_hold(d: jax.Array, check: FingerCheck) -> jax.Array:
    """[H, W] depth (metres, rotated frame) -> [H, W] bool: the band the jaws sweep when they
    close holds something higher than ``check.min_held_m``."""
    return _over_jaw_band(d, check, -jnp.inf, jax.lax.max) > check.min_held_m


def jaws_hold_map(depth: jax.Array, num_rotations: int = 16, padded_size: int = 320,
                  check: FingerCheck = FingerCheck()) -> jax.Array:
    """[H, W] depth (metres) -> [R, H, W] bool: at rotation k and pixel (row, col) the closing
    jaws sweep over something (``FingerCheck.min_held_m``), in the frames ``grasp_q_map`` uses.
    A grasp on empty table beside the objects can only fail."""
    return _per_rotation(depth.astype(jnp.float32), lambda d: _jaws_hold(d, check), num_rotations, padded_size)


def grasp_check_map(depth: jax.Array, num_rotations: int = 16, padded_size: int = 320,
                    check: FingerCheck = FingerCheck()) -> jax.Array:
    """[R, H, W] bool: ``finger_clear_map`` and (if ``check.min_held_m`` > 0) ``jaws_hold_map``,
    in one pass over the rotations. What the planners apply to the GN map in clutter removal."""
    if check.min_held_m <= 0:
        return finger_clear_map(depth, num_rotations, padded_size, check)
    rule = lambda d: _fingers_clear(d, check) & _jaws_hold(d, check)
    return _per_rotation(depth.astype(jnp.float32), rule, num_rotations, padded_size)


def _one_object_between(seg: jax.Array, check: FingerCheck) -> jax.Array:
    """[H, W] int segmentation (rotated frame: jaws close along columns; 0 = table) -> [H, W]
    bool: the band the jaws sweep when they close (rows +- ``finger_rows``, cols inside the
    fingers' inner edges) holds at most one object id."""
    seg = seg.astype(jnp.int32)
    big = jnp.iinfo(jnp.int32).max
    hi = _over_jaw_band(seg, check, jnp.int32(0), jax.lax.max)
    lo = _over_jaw_band(jnp.where(seg > 0, seg, big), check, jnp.int32(big), jax.lax.min)
    return (hi == 0) | (hi == lo)


def one_object_map(seg: jax.Array, num_rotations: int = 16, padded_size: int = 320,
                   check: FingerCheck = FingerCheck()) -> jax.Array:
    """[H, W] int segmentation (0 = table) -> [R, H, W] bool: at rotation k and pixel (row, col)
    the closing jaws sweep over one object at most, in the frames ``grasp_q_map`` uses.

    A grasp whose jaws close across two objects squeezes them together and seldom lifts either
    (the pair of triangles of DIPN hard). Heights are not compared: any other object's pixel
    inside the band counts.
    """
    return _per_rotation(seg.astype(jnp.int32), lambda s: _one_object_between(s, check), num_rotations, padded_size)


def _clear_at(x: jax.Array, ks: jax.Array, pixel_rc: jax.Array, config: GNConfig,
              check: FingerCheck) -> jax.Array:
    """[n] bool: ``finger_clear_map`` at image pixel ``pixel_rc`` for rotations ``ks``, read in
    the rotated inputs ``x`` [n, P, P, 4] the net already ran on (no extra rotation)."""
    depth = x[..., 3] * config.depth_std + config.depth_mean  # the rotated raw depth [n, P, P]
    p = config.padded_size
    angles = rotation_angles(config.num_rotations)[ks]
    src = jax.vmap(lambda a: image_ops.unrotate_points(jnp.asarray(pixel_rc, jnp.float32), a, config.pad,
                                                       (p, p)))(angles)
    clear = jax.vmap(lambda d: _fingers_clear(d, check))(depth)  # [n, P, P]
    return jax.vmap(lambda m, s_: image_ops.sample(m.astype(jnp.float32), s_, "nearest"))(clear, src) > 0.5


def _negatives(q: jax.Array, clear: jax.Array, rotation: jax.Array, label: jax.Array, r: int,
               delta: float) -> jax.Array:
    """Mean Huber of q [R] over the blocked rotations [R] (not the executed pair) after a success."""
    executed = jnp.zeros(r, bool).at[_executed_pair(rotation, r)].set(True)
    neg = (~clear & ~executed & (jnp.asarray(label) > 0.5)).astype(jnp.float32)
    return (neg * huber(q, delta)).sum() / jnp.maximum(neg.sum(), 1.0)


def collision_negatives_loss(params: Any, obs: Obs, rotation: jax.Array, pixel_rc: jax.Array,
                             label: jax.Array, *, config: GNConfig = GNConfig(), delta: float = 1.0,
                             check: FingerCheck = FingerCheck()) -> jax.Array:
    """[] The originals' collision negatives for one grasp (anchors §4, ``get_neg``).

    After a successful grasp, every other rotation at the executed pixel whose fingers would
    land on something (``finger_clear_map``) is labelled 0; returns the mean Huber loss over
    those rotations (0 after a failure, or when none collides). Runs the net at all R rotations.
    """
    return _grasp_terms(params, obs, rotation, pixel_rc, label, config=config, positive_weight=1.0, delta=delta,
                        with_map=False, with_collision=True, check=check)[2]


def _grasp_terms(params: Any, obs: Obs, rotation: jax.Array, pixel_rc: jax.Array, label: jax.Array, *,
                 config: GNConfig, positive_weight: float, delta: float, with_map: bool,
                 with_collision: bool, fg: ForegroundConfig = ForegroundConfig(),
                 check: FingerCheck = FingerCheck()) -> tuple[jax.Array, jax.Array, jax.Array]:
    """One grasp's (q at the executed pair [2], heuristic-map loss [], collision loss []).

    With collisions the net runs once at all R rotations and the executed pair is read from
    them; otherwise only the pair runs. Terms that are off are 0.
    """
    r = config.num_rotations
    pair = _executed_pair(rotation, r)
    zero = jnp.zeros((), jnp.float32)
    if with_collision:
        ks = jnp.arange(r)
        x, y, q_all = _outputs_at(params, obs, ks, pixel_rc, config)
        coll = _negatives(q_all, _clear_at(x, ks, pixel_rc, config, check), rotation, label, r, delta)
        x, y, q = x[pair], y[pair], q_all[pair]
    else:
        x, y, q = _outputs_at(params, obs, pair, pixel_rc, config)
        coll = zero
    map_loss = zero
    if with_map:
        depth = x[..., 3] * config.depth_std + config.depth_mean  # the rotated raw depth
        labels = jax.vmap(lambda dd: foreground_labels(dd, fg))(depth)
        w = jnp.where(labels > 0, positive_weight, 1.0)
        map_loss = (w * huber(y.astype(jnp.float32) - labels, delta)).mean()
    return q, map_loss, coll


def gn_loss(params: Any, obs: Obs, rotation: jax.Array, pixel_rc: jax.Array, label: jax.Array, *,
            config: GNConfig = GNConfig(), positive_weight: float = 2.0, delta: float = 1.0,
            valid: jax.Array | None = None, map_weight: float | jax.Array = 0.0,
            collision_weight: float = 0.0) -> jax.Array:
    """GN training loss on a batch of executed grasps (the reference's label scheme).

    obs: batched Obs [B, ...]; rotation [B] int (0..R-1); pixel_rc [B, 2] int (row, col);
    label [B] float (1 = success, 0 = failure); valid [B] bool (optional).
    Per grasp: w * (huber(q_k - y) + huber(q_{k+R/2} - y)) with w = positive_weight if y > 0.5
    else 1 (the reference's pixel-sum of a weighted SmoothL1 map). Returns the mean over valid
    grasps (scalar).

    map_weight > 0 adds ``map_weight`` x the pixel-mean loss of both rotated outputs to the
    originals' heuristic grasp map (``foreground_labels``): the supervision that calibrates the
    whole map, where the executed pixel alone leaves every other pixel free.

    collision_weight > 0 (static) adds that x ``collision_negatives_loss`` per grasp. The net
    then runs at all R rotations of each grasp (R/2 times the cost of the executed pair alone),
    and the executed pair is read from that same pass.
    """
    with_map = not (isinstance(map_weight, (int, float)) and map_weight == 0)
    label = jnp.asarray(label, jnp.float32)
    q, map_loss, coll = jax.vmap(lambda o, k, px, y: _grasp_terms(
        params, o, k, px, y, config=config, positive_weight=positive_weight, delta=delta, with_map=with_map,
        with_collision=bool(collision_weight)))(obs, rotation, pixel_rc, label)
    w = jnp.where(label > 0.5, positive_weight, 1.0)
    per = w * huber(q - label[:, None], delta).sum(-1) + map_weight * map_loss + collision_weight * coll
    if valid is None:
        return per.mean()
    valid = valid.astype(jnp.float32)
    return (per * valid).sum() / jnp.maximum(valid.sum(), 1.0)


@dataclasses.dataclass(frozen=True)
class TargetGraspConfig:
    """VFT's target-focused post-processing of GN maps (vft:push_predictor.py:518-588), pixels.

    crowd_kernel: (rows, cols) footprint in which other objects' pixels are counted (13 x 40:
        safety width x inner opening); > crowd_half -> Q/2, > crowd_zero -> 0 (26 and 52).
    collision_kernel: (rows, cols) = (finger width 11, outer span 63); only the two outer pads of
        ``collision_pad_px`` columns count; > collision_max_px object pixels -> Q = 0.
        (The original's uint8 arithmetic makes its "> 5" fire on a single pixel and zeroes an
        off-centre 42-column band; here the pads are symmetric, 11 px each, threshold 5 pixels.)
    """

    crowd_kernel: tuple[int, int] = (13, 40)
    crowd_half: int = 26
    crowd_zero: int = 52
    collision_kernel: tuple[int, int] = (11, 63)
    collision_pad_px: int = 11
    collision_max_px: int = 5
    check_collision: bool = True


TIE_EPS_PX = 1e-3  # added to the target rules' sampling coordinates before rounding (see target_grasp_q)


def target_grasp_q(q_map: jax.Array, seg: jax.Array, target_slot: jax.Array, *,
                   padded_size: int = 320, post: TargetGraspConfig = TargetGraspConfig(),
                   window_px: int | None = None) -> jax.Array:
    """Restrict a GN map [R, H, W] to one target object and apply VFT's crowding/collision rules.

    seg [H, W] int (slot + 1, 0 = table); target_slot: traced int. The counts are taken in each
    rotation's frame exactly as the original (pad to ``padded_size``, rotate the masks by
    phi_k with nearest sampling, box-filter, rotate the factor back with nearest sampling, crop).
    Returns [R, H, W]: 0 outside the target's mask.

    window_px: compute the rules only in a ``window_px`` square around the midpoint of the
    target's bounding box and in the slice of each rotated frame it maps to: the same pixels and
    the same sums, so the same map whenever that box spans at most window_px - 1 pixels each way
    (64 holds any object up to 12.6 cm across, every object of both libraries: at most 11.2 cm),
    at (window_px / 224)^2 of the unrotation and about a sixth of the rotated pixels. None = the
    whole frame. Both sample at coordinates moved by ``TIE_EPS_PX``, so a coordinate on a pixel
    boundary (the 45 deg diagonals hit them) rounds the same way in both, whatever the compiler
    does with its last bit.
    """
    num_rot, height, width = q_map.shape
    target = seg == (jnp.asarray(target_slot, seg.dtype) + 1)
    objects = seg > 0
    f = _target_factor(target, objects & ~target, objects, num_rot, padded_size, post, window_px)
    return jnp.where(target[None], q_map * f, 0.0)


def target_grasp_q_window(q_window: jax.Array, origin: jax.Array, seg: jax.Array, target_slot: jax.Array, *,
                          padded_size: int = 320, post: TargetGraspConfig = TargetGraspConfig()) -> jax.Array:
    """``target_grasp_q`` on a window's maps: q_window [R, n, n] the GN's map in the n px square
    at image pixel ``origin`` (``grasp_q_window_maps``) -> [R, n, n], the square of
    ``target_grasp_q(paste_window(q_window, origin, ...), seg, target_slot, window_px=n)`` (0 on
    the square's pixels outside the image), without the whole image's maps: its max and sum,
    with 0 for the pixels outside the square, are the whole map's."""
    num_rot, n = q_window.shape[0], q_window.shape[1]
    target = seg == (jnp.asarray(target_slot, seg.dtype) + 1)
    objects = seg > 0
    f, _ = _target_factor_window(target, objects & ~target, objects, num_rot, padded_size, post, n, origin)
    in_target = crop_window(target[None], origin, n, False)  # [1, n, n]: False outside the image
    return jnp.where(in_target, q_window * f, 0.0)


def _target_factor(target: jax.Array, others: jax.Array, objects: jax.Array, num_rot: int,
                   padded_size: int, post: TargetGraspConfig, window_px: int | None) -> jax.Array:
    """``target_grasp_q``'s factor [R, H, W] in {0, 0.5, 1}: over the whole image (window_px None),
    or in a window around the target and 1 elsewhere (the caller zeroes what is not the target).

    The rotated frame is sliced from the padded frame's integer grid and sampled with the same
    coordinates, so every count a window pixel reads is the full frame's.
    """
    if window_px is None:
        return _target_factor_window(target, others, objects, num_rot, padded_size, post, None)[0]
    f, origin = _target_factor_window(target, others, objects, num_rot, padded_size, post, window_px)
    return paste_window(f, origin, target.shape, 1.0)


def _target_factor_window(target: jax.Array, others: jax.Array, objects: jax.Array, num_rot: int,
                          padded_size: int, post: TargetGraspConfig, window_px: int | None,
                          origin: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """``_target_factor`` before the paste: ([R, h, w] factor, [2] image pixel of its corner);
    the whole image (corner 0) when ``window_px`` is None. ``origin``: the window's corner when the
    caller has it (else ``target_window_origin(target, window_px)``)."""
    height, width = target.shape
    pad = (padded_size - height) // 2
    p = padded_size
    ch, cw = post.crowd_kernel
    kh, kw = post.collision_kernel
    half_span = kw // 2
    inner = half_span - post.collision_pad_px  # pads cover |col offset| in (inner, half_span]
    row_off = image_ops.box_offsets(post.collision_kernel)[0]
    # the crowd box on the others, the two pads together on all objects: band sums (matrix products)
    crowd_box = image_ops.box_offsets(post.crowd_kernel)
    pad_cols = ((-half_span, -inner - 1), (inner + 1, half_span))
    masks = jnp.stack([others, objects], -1).astype(jnp.int32)  # [H, W, 2]
    centre = jnp.asarray(image_ops.image_centre(p, p), jnp.float32)
    if window_px is None:
        out_hw, origin, span = (height, width), jnp.zeros(2, jnp.int32), (p, p)
    else:
        if window_px < 2:
            raise ValueError(f"target_grasp_q: window_px={window_px} must be at least 2 pixels")
        n = window_px
        if origin is None:
            origin = target_window_origin(target, n)  # window (0, 0), image px
        out_hw = (n, n)
        # a window pixel lands within `reach` of where the window's centre does (the roundings and
        # the even slice start included); the sums read `margin` beyond
        reach = math.ceil(n / 2 * math.sqrt(2.0)) + 3
        margin = (max(ch // 2, ch - 1 - ch // 2, kh // 2, kh - 1 - kh // 2),
                  max(cw // 2, cw - 1 - cw // 2, half_span))
        reach_margin = jnp.asarray([reach + margin[0], reach + margin[1]], jnp.int32)
        span = (2 * (reach + margin[0]) + 1, 2 * (reach + margin[1]) + 1)
        mid = origin.astype(jnp.float32) + n // 2 + pad - centre  # the window's centre, from the frame's
    out_px = origin.astype(jnp.float32) + image_ops.pixel_grid(*out_hw)  # [h, w, 2] image px

    def factor(angle):
        if window_px is None:
            start = jnp.zeros(2, jnp.int32)
        else:  # the slice around where the window's centre lands; even, so ties round as the frame's
            at = image_ops.rotate_points(mid, angle) + centre
            start = jnp.round(at).astype(jnp.int32) - reach_margin
            start = start - start % 2
        grid = start.astype(jnp.float32) + image_ops.pixel_grid(*span)  # [Sr, Sc, 2] rotated-frame px
        src = image_ops.rotate_points(grid - centre, -angle) + centre - pad + TIE_EPS_PX  # as rotate_image
        inside = (grid[..., 0] >= 0) & (grid[..., 0] <= p - 1) & (grid[..., 1] >= 0) & (grid[..., 1] <= p - 1)
        rot = jnp.where(inside[..., None], image_ops.sample(masks, src, "nearest"), 0)  # [Sr, Sc, 2]
        crowd = image_ops.band_sum(rot[..., 0], *crowd_box)  # [Sr, Sc] the others' pixels in the crowd box
        f = jnp.where(crowd > post.crowd_half, 0.5, 1.0)
        f = jnp.where(crowd > post.crowd_zero, 0.0, f)
        if post.check_collision:
            pads = image_ops.band_sum(rot[..., 1], row_off, pad_cols)  # all objects' pixels under both pads
            f = jnp.where(pads > post.collision_max_px, 0.0, f)
        back = image_ops.rotate_points(out_px + pad - centre, angle) + centre  # as unrotate_crop
        return image_ops.sample(f, back - start.astype(jnp.float32) + TIE_EPS_PX, "nearest", fill=0.0)

    return jax.vmap(factor)(rotation_angles(num_rot)), origin  # [R, h, w]


def best_grasp(q_map: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Argmax of a [R, H, W] map -> (q, rotation k, row, col)."""
    r, h, w = q_map.shape
    i = jnp.argmax(q_map.reshape(-1))
    k, rc = jnp.divmod(i, h * w)
    row, col = jnp.divmod(rc, w)
    return q_map.reshape(-1)[i], k, row, col
