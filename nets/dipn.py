"""DIPN: the Deep Interaction Prediction Network (push prediction), VFT's version by default.

Everything it sees comes from one ``Obs`` and one ``PushAction`` (no simulator state):

* the push frame (``nets.push_frame``): scene rotated/shifted so the push runs along +row from
  ``start_px`` (40, 112);
* scene image [S, S, 2]: occupancy (depth > 0.01 m) and the push-swept band (17 px wide, rows
  [start, start + L)), normalised;
* per object slot: a [C, C] crop (C = 60) of its mask (``seg == slot + 1``) centred on its mask
  centroid in the frame, normalised, and the centroid itself (frame pixels);
* action vector [r0, c0, r0 + L, c0].

Network (vft:push_net.py): ResNet-10 encoders (BasicBlock [1,1,1,1]; scene -> 512, object crop ->
64), state 2->8->16, action 4->8->16, e_i = [state, crop] (80);
h_i = f_D([a, e_i]) + sum_{j != i, j active} f_I([a, e_i, e_j]) with f_D 96->256->256 and f_I
176->256->256->256; decoder [scene 512, h_i 256] = 768 -> 256 -> 64 -> 16 -> 3 -> ReLU -> 3.

Output per slot: (dx_px, dy_px, dtheta_deg) in the push frame (dx along the push), as the original;
``predict_world_deltas`` maps them to (dx_m, dy_m, dyaw_rad) in the world. O slots are fixed; a
slot counts only if it is ``active`` *and* has at least ``min_mask_px`` visible pixels (a detector
would not see it either); other slots get zero output and do not influence anyone.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from mjx_clutter.types import Obs, PushAction
from nets import image_ops
from nets.gn import huber
from nets.layers import MLP, Norm, ResNetEncoder, StemImpl
from nets.push_frame import PushFrame, frame_to_world_deltas, make_push_frame, world_to_frame_deltas


@dataclasses.dataclass(frozen=True)
class DIPNConfig:
    """Static DIPN configuration (hashable). Pixel sizes are frame pixels (2 mm)."""

    image_size: int = 224          # frame window side S
    crop_size: int = 60            # object crop side C
    start_px: tuple[int, int] = (40, 112)  # (row, col) frame pixel where every push starts (runs along +row)
    push_mask_width_px: int = 17   # push-band width, px (odd): VFT 17 (+-8), DIPN-ICRA 23
    occupancy_depth_m: float = 0.01  # scene input: a pixel is occupied where depth exceeds this (m)
    scene_mean: tuple[float, float] = (0.0646, 0.0125)  # VFT occupancy / push-mask normalisation
    scene_std: tuple[float, float] = (0.2410, 0.1113)  # std of the (occupancy, push band) scene channels
    obj_mean: float = 0.1900       # mean of the object-mask crops (input = (mask - mean) / std)
    obj_std: float = 0.3707        # std of the object-mask crops
    block: Literal["basic", "bottleneck"] = "basic"  # ResNet block of both DIPN encoders
    stage_sizes: tuple[int, ...] = (1, 1, 1, 1)  # DIPN encoders: blocks per ResNet stage
    stage_features: tuple[int, ...] = (64, 128, 256, 512)  # DIPN encoders: width per stage (bottleneck: x4)
    stem_features: int = 64        # DIPN encoders: width of the 7x7 stride-2 stem conv
    norm: Norm = "none"            # DIPN encoders: "none" (as the original) or GroupNorm
    scene_features: int = 512      # scene encoder output width
    obj_features: int = 64         # object-crop encoder output width
    action_features: tuple[int, ...] = (8, 16)  # MLP widths of the action encoder ([r0, c0, r0 + L, c0])
    state_features: tuple[int, ...] = (8, 16)  # MLP widths of the object-centroid encoder (frame px)
    direct_features: tuple[int, ...] = (256, 256)  # MLP widths of f_D (action, one object); last = interact's
    interact_features: tuple[int, ...] = (256, 256, 256)  # MLP widths of f_I (action, object pair)
    decoder_features: tuple[int, ...] = (256, 64, 16, 3, 3)  # decoder MLP widths; last = 3 (dx, dy, dtheta)
    min_mask_px: int = 1           # visible mask pixels a slot needs to count (else zero output)
    dtype: str = "float32"         # DIPN compute dtype ("float32" or "bfloat16"); parameters stay float32
    stem_impl: StemImpl = "conv"   # encoders' 7x7/2 stem: "conv" or "space_to_depth" (same weights and result)

    def __post_init__(self):
        if self.direct_features[-1] != self.interact_features[-1]:
            raise ValueError("DIPNConfig: direct_features and interact_features must end with the same width")
        if self.decoder_features[-1] != 3:
            raise ValueError("DIPNConfig.decoder_features must end with 3 (dx, dy, dtheta)")
        if self.push_mask_width_px < 1 or self.push_mask_width_px % 2 == 0:
            raise ValueError(f"DIPNConfig.push_mask_width_px={self.push_mask_width_px} must be odd and positive "
                             "(a band centred on the push line, half-width (w - 1) / 2 px)")
        if len(self.stage_sizes) != len(self.stage_features) or not self.stage_sizes:
            raise ValueError(f"DIPNConfig.stage_sizes {self.stage_sizes} and stage_features {self.stage_features} "
                             "need one entry per ResNet stage each (the same number, at least one)")
        if self.stem_impl not in ("conv", "space_to_depth"):
            raise ValueError(f"DIPNConfig.stem_impl must be 'conv' or 'space_to_depth', got {self.stem_impl!r}")
        jnp.dtype(self.dtype)

    @classmethod
    def icra(cls, **kw) -> DIPNConfig:
        """DIPN (ICRA 2021) sizes: "resnet18" = Bottleneck [2,2,2,2] encoders, f_D 96->128->128,
        f_I 176->128^3, decoder 640->256->64->32->16->3, 23 px push band, DIPN normalisation."""
        base = dict(block="bottleneck", stage_sizes=(2, 2, 2, 2), push_mask_width_px=23,
                    scene_mean=(0.0635, 0.0289), scene_std=(0.2439, 0.1675), obj_mean=0.2236,
                    obj_std=0.4167, direct_features=(128, 128), interact_features=(128, 128, 128),
                    decoder_features=(256, 64, 32, 16, 3))
        return cls(**{**base, **kw})

    @classmethod
    def small(cls, **kw) -> DIPNConfig:
        """CPU-test size: 64 px frame, 24 px crops, widths 8-16."""
        base = dict(image_size=64, crop_size=24, start_px=(12, 32), push_mask_width_px=7,
                    stage_features=(8, 8, 16, 16), stem_features=8, scene_features=32,
                    obj_features=16, direct_features=(32, 32), interact_features=(32, 32, 32),
                    decoder_features=(32, 16, 3, 3))
        return cls(**{**base, **kw})


class PushPredictionNet(nn.Module):
    """The network on prepared inputs (any leading batch dims ``*B``).

    scene [*B, S, S, 2], crops [*B, O, C, C], poses [*B, O, 2] (frame px), action [*B, 4],
    active [*B, O] bool -> [*B, O, 3] (dx_px, dy_px, dtheta_deg); zero on inactive slots.
    """

    config: DIPNConfig

    @nn.compact
    def __call__(self, scene, crops, poses, action, active):
        cfg = self.config
        dt = jnp.dtype(cfg.dtype)
        batch = active.shape[:-1]
        num_slots = active.shape[-1]
        enc = dict(stage_sizes=cfg.stage_sizes, stage_features=cfg.stage_features,
                   stem_features=cfg.stem_features, block=cfg.block, norm=cfg.norm, dtype=dt,
                   stem_impl=cfg.stem_impl)
        s = cfg.image_size
        g = ResNetEncoder(out_features=cfg.scene_features, name="scene_encoder", **enc)(
            scene.reshape((-1, s, s, 2)).astype(dt)).reshape(batch + (-1,))
        c = cfg.crop_size
        img = ResNetEncoder(out_features=cfg.obj_features, name="object_encoder", **enc)(
            crops.reshape((-1, c, c, 1)).astype(dt)).reshape(batch + (num_slots, -1))
        st = MLP(cfg.state_features, dtype=dt, name="state_encoder")(poses.astype(dt))
        a = MLP(cfg.action_features, dtype=dt, name="action_encoder")(action.astype(dt))
        e = jnp.concatenate([st, img], -1)  # [*B, O, 80]
        a_o = jnp.broadcast_to(a[..., None, :], batch + (num_slots, a.shape[-1]))
        dy_in = jnp.concatenate([a_o, e], -1)  # [*B, O, 96]
        direct = MLP(cfg.direct_features, dtype=dt, name="direct")(dy_in)
        pair = jnp.concatenate([
            jnp.broadcast_to(dy_in[..., :, None, :], batch + (num_slots, num_slots, dy_in.shape[-1])),
            jnp.broadcast_to(e[..., None, :, :], batch + (num_slots, num_slots, e.shape[-1])),
        ], -1)  # [*B, O(i), O(j), 176]
        inter = MLP(cfg.interact_features, dtype=dt, name="interact")(pair)
        not_self = ~jnp.eye(num_slots, dtype=bool).reshape((1,) * len(batch) + (num_slots, num_slots))
        others = active[..., None, :] & not_self  # [*B, i, j]
        h = direct + jnp.where(others[..., None], inter, 0).sum(-2)
        g_o = jnp.broadcast_to(g[..., None, :], batch + (num_slots, g.shape[-1]))
        out = MLP(cfg.decoder_features, relu_last=False, dtype=dt, name="decoder")(
            jnp.concatenate([g_o, h], -1)).astype(jnp.float32)
        return jnp.where(active[..., None], out, 0.0)


@struct.dataclass
class DIPNInputs:
    """Prepared network inputs for one (obs, push); see ``PushPredictionNet``."""

    scene: jax.Array   # [S, S, 2] normalised
    crops: jax.Array   # [O, C, C] normalised
    poses: jax.Array   # [O, 2] centroids, frame pixels
    action: jax.Array  # [4]
    active: jax.Array  # [O] bool: active and visible
    frame: PushFrame


def slot_centroids(seg: jax.Array, num_slots: int) -> tuple[jax.Array, jax.Array]:
    """Mask centroids of every slot from seg [H, W] -> ([O, 2] (row, col) px, [O] pixel counts)."""
    ids = jnp.arange(1, num_slots + 1, dtype=seg.dtype)
    return image_ops.mask_centroids(seg[None] == ids[:, None, None])


def mirror_frame_deltas(deltas: jax.Array, mirror: jax.Array | bool) -> jax.Array:
    """[..., 3] frame (dx, dy, dtheta) -> (dx, -dy, -dtheta) where ``mirror`` (broadcast to [...])."""
    flip = jnp.where(jnp.asarray(mirror)[..., None], jnp.asarray([1.0, -1.0, -1.0]), 1.0)
    return deltas * flip


def dipn_inputs(obs: Obs, active: jax.Array, push: PushAction, *,
                config: DIPNConfig = DIPNConfig(), mirror: jax.Array | bool = False) -> DIPNInputs:
    """Build the network inputs from images alone (unbatched; vmap over pushes / scenes).

    mirror (traced bool): see the scene mirrored about the push line (frame col ``start_px[1]``),
    exactly as the inputs of the mirrored scene; that scene's motion is the frame deltas with dy
    and dtheta negated (``mirror_frame_deltas``). The returned ``frame`` is the unmirrored one.
    """
    cfg = config
    num_slots = active.shape[-1]
    frame = make_push_frame(push, cfg.start_px)
    s = cfg.image_size
    r0, c0 = cfg.start_px

    def flip(q):  # frame (row, col) -> its mirror image about the push line, where mirror
        return jnp.where(mirror, q * jnp.asarray([1.0, -1.0]) + jnp.asarray([0.0, 2.0 * c0]), q)

    grid = image_ops.pixel_grid(s, s)
    occ = (image_ops.sample(obs.depth, frame.from_frame(flip(grid)), "nearest") > cfg.occupancy_depth_m)
    occ = occ.astype(jnp.float32)
    half = cfg.push_mask_width_px // 2
    rows, cols = grid[..., 0], grid[..., 1]
    # rows [r0, r0 + L) x cols c0 +- half, as vft:dataset.py (17 x 37 px for VFT's 0.074 m push)
    band = ((rows >= r0) & (rows < r0 + frame.length_px - 1e-3) & (jnp.abs(cols - c0) <= half))
    band = band.astype(jnp.float32)
    scene = jnp.stack([occ, band], -1)
    scene = (scene - image_ops.bcast_last(jnp.asarray(cfg.scene_mean), scene)) / image_ops.bcast_last(
        jnp.asarray(cfg.scene_std), scene)

    centroid_img, count = slot_centroids(obs.seg, num_slots)
    vis = active & (count >= cfg.min_mask_px)
    centroid = flip(frame.to_frame(centroid_img))  # [O, 2]
    c = cfg.crop_size
    offsets = image_ops.pixel_grid(c, c) - (c // 2)  # -30 .. 29 as VFT's [cy-30:cy+30]
    q = jnp.round(centroid)[:, None, None, :] + offsets[None]  # [O, C, C, 2] frame px
    seg_crop = image_ops.sample(obs.seg, frame.from_frame(flip(q)), "nearest")  # [O, C, C]
    ids = jnp.arange(1, num_slots + 1, dtype=obs.seg.dtype)[:, None, None]
    crops = ((seg_crop == ids).astype(jnp.float32) - cfg.obj_mean) / cfg.obj_std
    poses = jnp.where(vis[:, None], centroid, 0.0)
    return DIPNInputs(scene, crops, poses, frame.action_vector(), vis, frame)


def init_dipn(key: jax.Array, config: DIPNConfig = DIPNConfig(), num_slots: int = 2) -> Any:
    """Random DIPN parameters (independent of the slot count)."""
    s, c = config.image_size, config.crop_size

    def init(k):
        return PushPredictionNet(config).init(
            k, jnp.zeros((1, s, s, 2)), jnp.zeros((1, num_slots, c, c)), jnp.zeros((1, num_slots, 2)),
            jnp.zeros((1, 4)), jnp.ones((1, num_slots), bool))["params"]

    return jax.jit(init)(key)


def abstract_dipn_params(config: DIPNConfig = DIPNConfig()) -> Any:
    """ShapeDtypeStruct pytree of DIPN parameters, without allocating them."""
    return jax.eval_shape(lambda: init_dipn(jax.random.key(0), config))


def apply_dipn(params: Any, inputs: DIPNInputs, *, config: DIPNConfig = DIPNConfig()) -> jax.Array:
    """Network on prepared inputs (leading batch dims allowed) -> [*B, O, 3] frame deltas."""
    return PushPredictionNet(config).apply(
        {"params": params}, inputs.scene, inputs.crops, inputs.poses, inputs.action, inputs.active)


def predict_frame_deltas(params: Any, obs: Obs, active: jax.Array, push: PushAction, *,
                         config: DIPNConfig = DIPNConfig()) -> tuple[jax.Array, DIPNInputs]:
    """[O, 3] (dx_px, dy_px, dtheta_deg) in the push frame, and the inputs (frame, visibility)."""
    inputs = dipn_inputs(obs, active, push, config=config)
    return apply_dipn(params, inputs, config=config), inputs


def predict_world_deltas(params: Any, obs: Obs, active: jax.Array, push: PushAction, *,
                         config: DIPNConfig = DIPNConfig()) -> jax.Array:
    """Predicted motion of every slot under ``push``: [O, 3] (dx_m, dy_m, dyaw_rad), world frame.

    Zero for inactive or invisible slots. Unbatched: ``jax.vmap`` over K pushes
    (``in_axes=(None, None, None, 0)``) scores K candidates in one call.
    """
    pred, inputs = predict_frame_deltas(params, obs, active, push, config=config)
    return jnp.where(inputs.active[:, None], frame_to_world_deltas(inputs.frame, pred), 0.0)


def smooth_l1(x: jax.Array, beta: float = 1.0) -> jax.Array:
    """torch ``SmoothL1Loss(beta)`` elementwise."""
    return huber(x, beta)


def masked_smooth_l1(pred: jax.Array, target: jax.Array, active: jax.Array, beta: float = 2.0) -> jax.Array:
    """Mean SmoothL1 over the 3 outputs of every active slot ([..., O, 3] each, active [..., O])."""
    m = jnp.broadcast_to(active[..., None], pred.shape).astype(jnp.float32)
    return (smooth_l1(pred - target, beta) * m).sum() / jnp.maximum(m.sum(), 1.0)


def dipn_loss(params: Any, obs: Obs, active: jax.Array, push: PushAction, target_world: jax.Array, *,
              config: DIPNConfig = DIPNConfig(), beta: float = 2.0) -> jax.Array:
    """Training loss on a batch of pushes (SmoothL1, VFT beta = 2), masked over absent slots.

    obs [B, ...], active [B, O], push [B], target_world [B, O, 3] (dx_m, dy_m, dyaw_rad) -> scalar.
    Targets are converted to the push frame (dx_px, dy_px, dtheta_deg, yaw wrapped) as the
    original trains on.
    """
    inputs = jax.vmap(lambda o, a, p: dipn_inputs(o, a, p, config=config))(obs, active, push)
    pred = apply_dipn(params, inputs, config=config)
    target = jax.vmap(world_to_frame_deltas)(inputs.frame, target_world)
    return masked_smooth_l1(pred, target, inputs.active, beta)
