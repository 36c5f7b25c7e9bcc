"""Flax Linen building blocks: torchvision-style ResNets (BasicBlock / Bottleneck), an FPN's stride-4
level, and small MLPs. Inputs are NHWC with any leading batch dims.

The originals use ``FrozenBatchNorm2d`` with default buffers and random init, i.e. **no**
normalisation at all in their backbones; ``norm="none"`` reproduces that (bias-free convs, as
torchvision). ``norm="group"`` swaps in GroupNorm (batch-independent, no mutable state).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Literal

import flax.linen as nn
import jax
import jax.numpy as jnp

Norm = Literal["none", "group"]
BlockKind = Literal["basic", "bottleneck"]


def variance_scaling(scale: float, mode: Literal["fan_in", "fan_out", "fan_avg"],
                     distribution: Literal["normal", "truncated_normal", "uniform"]):
    """``jax.nn.initializers.variance_scaling`` (default axes), bit for bit, drawn flat.

    The random draw is made on a 1-D array and reshaped, which gives the same numbers (the
    counter-based threefry draw depends on the flat index only) but compiles much faster: XLA:CPU
    takes ~5-10 s to compile one threefry draw over a rank-4 conv kernel, ~0.3 s over a flat
    one, and the paper-size nets have dozens of them. ``tests/test_nets_layers.py`` checks the
    equality against jax's own initializer.
    """
    if mode not in ("fan_in", "fan_out", "fan_avg"):
        raise ValueError(f"unknown mode {mode!r}: expected 'fan_in', 'fan_out' or 'fan_avg'")
    if distribution not in ("normal", "truncated_normal", "uniform"):
        raise ValueError(f"unknown distribution {distribution!r}: expected 'normal', 'truncated_normal' or 'uniform'")

    def init(key: jax.Array, shape: Sequence[int], dtype: Any = jnp.float32) -> jax.Array:
        shape = tuple(int(d) for d in shape)
        if len(shape) < 2:
            raise ValueError(f"variance_scaling needs a kernel of rank >= 2, got shape {shape}")
        receptive = math.prod(shape[:-2])
        fan_in, fan_out = shape[-2] * receptive, shape[-1] * receptive
        denominator = {"fan_in": fan_in, "fan_out": fan_out, "fan_avg": (fan_in + fan_out) / 2}[mode]
        variance = jnp.array(scale / denominator, dtype=dtype)
        flat = (math.prod(shape),)
        if distribution == "truncated_normal":
            stddev = jnp.sqrt(variance) / jnp.array(.87962566103423978, dtype)
            out = jax.random.truncated_normal(key, -2, 2, flat, dtype) * stddev
        elif distribution == "normal":
            out = jax.random.normal(key, flat, dtype) * jnp.sqrt(variance)
        else:  # uniform
            out = jax.random.uniform(key, flat, dtype, -1) * jnp.sqrt(3 * variance)
        return out.reshape(shape)

    return init


# torchvision's ResNet init: kaiming_normal_(mode="fan_out", nonlinearity="relu").
conv_init = variance_scaling(2.0, "fan_out", "normal")
# flax's default Dense / Conv kernel init
lecun_normal = variance_scaling(1.0, "fan_in", "truncated_normal")


def _pad(k: int) -> tuple[int, int]:
    return (k // 2, (k - 1) // 2) if k % 2 == 0 else (k // 2, k // 2)


NORM_STATS = "norm_stats"  # the variable collection GroupNorm records its statistics in / reads them from


class GroupNorm(nn.Module):
    """``flax.linen.GroupNorm`` (same parameters ``scale`` / ``bias``, epsilon, fast variance and
    float32 statistics), whose per-sample statistics can be recorded or given.

    Applied with ``mutable=[NORM_STATS]`` it stores ``mean`` and ``var`` [B, G] of its input in
    the ``norm_stats`` collection, and with ``cell_px`` > 0 also ``cell_sum`` / ``cell_sum2``
    [B, H / cell_px, W / cell_px, G] (the sums of x and x^2 over each cell_px square of positions
    and the group's channels) and ``cell_n`` [B] (the values in one cell).

    Applied with a ``norm_stats`` collection (not mutable) it normalises with the given ``mean``
    / ``var`` instead of its input's own; or, given ``out_sum`` / ``out_sum2`` [B, G], ``out_n``
    [B] and ``own_cells`` [B, H / cell_px, W / cell_px], with the statistics of its own values in
    the cells ``own_cells`` marks together with those ``out_n`` other values
    (``nets.gn.grasp_q_window``: a window of a frame normalised as the whole frame was, or as the
    window's middle inside another frame would be). Otherwise it is flax's GroupNorm.
    """

    num_groups: int
    dtype: Any = jnp.float32
    epsilon: float = 1e-6
    cell_px: int = 0

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c, g = x.shape[-1], self.num_groups
        if c % g:
            raise ValueError(f"GroupNorm: {g} groups do not divide {c} channels")
        scale = self.param("scale", nn.initializers.ones, (c,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (c,), jnp.float32)
        given = self.has_variable(NORM_STATS, "mean") or self.has_variable(NORM_STATS, "out_sum")
        if given and not self.is_mutable_collection(NORM_STATS):
            if self.has_variable(NORM_STATS, "out_sum"):
                get = lambda name: self.get_variable(NORM_STATS, name)  # noqa: E731
                xg = x.reshape(x.shape[:-1] + (g, c // g)).astype(jnp.promote_types(x.dtype, jnp.float32))
                own = get("own_cells").astype(jnp.float32)[..., None]  # [B, h, w, 1]
                per_cell = self.cell_px * self.cell_px * (c // g)
                n = own.sum((1, 2)) * per_cell + get("out_n")[:, None]  # [B, 1]
                mean = ((_cell_sums(xg, self.cell_px) * own).sum((1, 2)) + get("out_sum")) / n
                mean2 = ((_cell_sums(xg * xg, self.cell_px) * own).sum((1, 2)) + get("out_sum2")) / n
                var = jnp.maximum(0.0, mean2 - mean * mean)
            else:
                mean, var = self.get_variable(NORM_STATS, "mean"), self.get_variable(NORM_STATS, "var")
        else:
            xg = x.reshape(x.shape[:-1] + (g, c // g)).astype(jnp.promote_types(x.dtype, jnp.float32))
            axes = tuple(range(1, x.ndim - 1)) + (x.ndim,)  # every position and the group's channels
            mean, mean2 = xg.mean(axes), (xg * xg).mean(axes)
            var = jnp.maximum(0.0, mean2 - mean * mean)
            if self.is_mutable_collection(NORM_STATS):
                self.put_variable(NORM_STATS, "mean", mean)
                self.put_variable(NORM_STATS, "var", var)
                if self.cell_px:
                    self.put_variable(NORM_STATS, "cell_sum", _cell_sums(xg, self.cell_px))
                    self.put_variable(NORM_STATS, "cell_sum2", _cell_sums(xg * xg, self.cell_px))
                    count = float(self.cell_px * self.cell_px * (c // g))  # values per cell and group
                    self.put_variable(NORM_STATS, "cell_n", jnp.full(x.shape[:1], count, jnp.float32))
        shape = mean.shape[:1] + (1,) * (x.ndim - 2) + (c,)
        mean = jnp.repeat(mean, c // g, axis=-1).reshape(shape)
        var = jnp.repeat(var, c // g, axis=-1).reshape(shape)
        y = x - mean
        mul = jax.lax.rsqrt(var + self.epsilon) * scale
        return jnp.asarray(y * mul + bias, self.dtype)


def _cell_sums(xg: jax.Array, cell: int) -> jax.Array:
    """[B, H, W, G, C/G] -> [B, H / cell, W / cell, G]: sums over each cell x cell square and the
    group's channels."""
    b, h, w, g, k = xg.shape
    if h % cell or w % cell:
        raise ValueError(f"GroupNorm: cell_px={cell} does not divide the {h} x {w} positions")
    return xg.reshape(b, h // cell, cell, w // cell, cell, g, k).sum((2, 4, 6))


class MaybeNorm(nn.Module):
    """Identity for ``kind="none"``; GroupNorm with gcd(8, C) groups for ``kind="group"``."""

    kind: Norm = "none"
    dtype: Any = jnp.float32
    cell_px: int = 0  # GroupNorm.cell_px: record cell sums too (nets.gn.frame_norm_stats(cells=True))

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        if self.kind == "none":
            return x
        if self.kind == "group":
            return GroupNorm(num_groups=math.gcd(8, x.shape[-1]), dtype=self.dtype, cell_px=self.cell_px)(x)
        raise ValueError(f"unknown norm {self.kind!r}: expected 'none' or 'group'")


def conv(features: int, kernel: int | tuple[int, int], stride: int = 1, *, bias: bool = False,
         dtype: Any = jnp.float32, name: str | None = None, kernel_init=conv_init) -> nn.Conv:
    """A conv with torch-style symmetric padding k//2 (so stride-s outputs are ceil(n / s))."""
    kh, kw = (kernel, kernel) if isinstance(kernel, int) else kernel
    return nn.Conv(features, (kh, kw), strides=(stride, stride), padding=(_pad(kh), _pad(kw)),
                   use_bias=bias, kernel_init=kernel_init, dtype=dtype, name=name)


class BasicBlock(nn.Module):
    """3x3 -> 3x3 residual block (expansion 1)."""

    features: int
    stride: int = 1
    norm: Norm = "none"
    dtype: Any = jnp.float32
    expansion = 1

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        y = conv(self.features, 3, self.stride, dtype=self.dtype)(x)
        y = nn.relu(MaybeNorm(self.norm, self.dtype)(y))
        y = conv(self.features, 3, dtype=self.dtype)(y)
        y = MaybeNorm(self.norm, self.dtype)(y)
        if self.stride != 1 or x.shape[-1] != self.features:
            x = MaybeNorm(self.norm, self.dtype)(conv(self.features, 1, self.stride, dtype=self.dtype)(x))
        return nn.relu(y + x)


class Bottleneck(nn.Module):
    """1x1 -> 3x3 (strided) -> 1x1 (x4) residual block, torchvision v1.5 layout."""

    features: int
    stride: int = 1
    norm: Norm = "none"
    dtype: Any = jnp.float32
    expansion = 4

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        out = self.features * self.expansion
        y = nn.relu(MaybeNorm(self.norm, self.dtype)(conv(self.features, 1, dtype=self.dtype)(x)))
        y = conv(self.features, 3, self.stride, dtype=self.dtype)(y)
        y = nn.relu(MaybeNorm(self.norm, self.dtype)(y))
        y = MaybeNorm(self.norm, self.dtype)(conv(out, 1, dtype=self.dtype)(y))
        if self.stride != 1 or x.shape[-1] != out:
            x = MaybeNorm(self.norm, self.dtype)(conv(out, 1, self.stride, dtype=self.dtype)(x))
        return nn.relu(y + x)


BLOCKS = {"basic": BasicBlock, "bottleneck": Bottleneck}


StemImpl = Literal["conv", "space_to_depth"]


def space_to_depth_conv7s2(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """``conv(F, 7, 2)`` (torch padding 3) of x [..., H, W, C] (H, W even) with kernel [7, 7, C, F],
    computed as a 4 x 4 stride-1 conv of the 2 x 2 space-to-depth of the padded input (4C channels).

    The same products and sums in another order: a direct conv with few input channels (the GN's
    4: colour and depth) uses a GPU's matrix units poorly; this one has 4x the channels and no stride.
    """
    *lead, h, w, c = x.shape
    if h % 2 or w % 2:
        raise ValueError(f"space_to_depth_conv7s2 needs even H and W, got {h} x {w}")
    f = kernel.shape[-1]
    x = x.reshape((-1, h, w, c))
    xp = jnp.pad(x, ((0, 0), (3, 3), (3, 3), (0, 0)))  # [N, H+6, W+6, C]
    n, hp, wp = xp.shape[0], (h + 6) // 2, (w + 6) // 2
    y = xp.reshape(n, hp, 2, wp, 2, c).transpose(0, 1, 3, 2, 4, 5).reshape(n, hp, wp, 4 * c)
    k8 = jnp.pad(kernel, ((0, 1), (0, 1), (0, 0), (0, 0)))  # [8, 8, C, F]: a zero tap row and column
    k4 = k8.reshape(4, 2, 4, 2, c, f).transpose(0, 2, 1, 3, 4, 5).reshape(4, 4, 4 * c, f)
    out = jax.lax.conv_general_dilated(y, k4, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return out.reshape((*lead, h // 2, w // 2, f))


class SpaceToDepthStem(nn.Module):
    """The ResNet stem conv (7x7, stride 2, no bias) by ``space_to_depth_conv7s2``: its kernel is
    the one ``conv(F, 7, 2)`` makes (same name, shape and init), so weights load into either."""

    features: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", conv_init, (7, 7, x.shape[-1], self.features), jnp.float32)
        return space_to_depth_conv7s2(x.astype(self.dtype), kernel.astype(self.dtype))


class ResNet(nn.Module):
    """Stem (7x7/2 conv + 3x3/2 max-pool) and 4 stages; returns [C2, C3, C4, C5] at strides 4..32."""

    stage_sizes: Sequence[int]
    stage_features: Sequence[int]
    stem_features: int = 64
    block: BlockKind = "basic"
    norm: Norm = "none"
    dtype: Any = jnp.float32
    stem_impl: StemImpl = "conv"

    @nn.compact
    def __call__(self, x: jax.Array) -> list[jax.Array]:
        if self.block not in BLOCKS:
            raise ValueError(f"unknown block {self.block!r}: expected one of {sorted(BLOCKS)}")
        block = BLOCKS[self.block]
        if self.stem_impl == "conv":
            x = conv(self.stem_features, 7, 2, dtype=self.dtype, name="stem")(x)
        elif self.stem_impl == "space_to_depth":
            x = SpaceToDepthStem(self.stem_features, self.dtype, name="stem")(x)
        else:
            raise ValueError(f"unknown stem_impl {self.stem_impl!r}: expected 'conv' or 'space_to_depth'")
        x = nn.relu(MaybeNorm(self.norm, self.dtype)(x))
        x = nn.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))
        feats = []
        for i, (n, f) in enumerate(zip(self.stage_sizes, self.stage_features)):
            for j in range(n):
                stride = 2 if (i > 0 and j == 0) else 1
                x = block(f, stride, self.norm, self.dtype, name=f"layer{i + 1}_{j}")(x)
            feats.append(x)
        return feats


class ResNetEncoder(nn.Module):
    """ResNet -> global average pool -> Dense(out_features) (torchvision's ``fc``)."""

    stage_sizes: Sequence[int]
    stage_features: Sequence[int]
    out_features: int
    stem_features: int = 64
    block: BlockKind = "basic"
    norm: Norm = "none"
    dtype: Any = jnp.float32
    stem_impl: StemImpl = "conv"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c5 = ResNet(self.stage_sizes, self.stage_features, self.stem_features, self.block,
                    self.norm, self.dtype, self.stem_impl, name="body")(x)[-1]
        pooled = jnp.mean(c5, axis=(-3, -2))
        return nn.Dense(self.out_features, dtype=self.dtype, kernel_init=lecun_normal, name="fc")(pooled)


def upsample2(x: jax.Array) -> jax.Array:
    """Nearest x2 upsampling of the two spatial axes of [..., H, W, C]."""
    return jnp.repeat(jnp.repeat(x, 2, axis=-3), 2, axis=-2)


class FPNLevel0(nn.Module):
    """torchvision ``FeaturePyramidNetwork`` output "0" (stride 4) only.

    lateral 1x1 convs on every level, nearest top-down path, one 3x3 output conv on level 0
    (the unused output convs of levels 1..3 and the max-pool level are not created).
    """

    features: int = 256
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, feats: Sequence[jax.Array]) -> jax.Array:
        inner = None
        for i in reversed(range(len(feats))):
            lateral = conv(self.features, 1, bias=True, dtype=self.dtype, name=f"inner{i}",
                           kernel_init=lecun_normal)(feats[i])
            if inner is None:
                inner = lateral
            else:
                top = upsample2(inner)
                if top.shape != lateral.shape:
                    raise ValueError(f"FPN level sizes do not halve exactly: {top.shape} vs {lateral.shape}")
                inner = lateral + top
        return conv(self.features, 3, bias=True, dtype=self.dtype, name="layer0",
                    kernel_init=lecun_normal)(inner)


def toeplitz_conv1(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """``conv(1, (kh, kw))`` of a one-channel image as one matrix product (same result).

    x: [..., H, W, 1]; kernel: [kh, kw, 1, 1] (flax layout, cross-correlation, torch-style
    padding ``_pad``). Each of the kh kernel rows becomes a banded [W, W] Toeplitz matrix; one
    [.. * (H + kh - 1), W] x [W, kh * W] product and a sum of kh row-shifted slices give the
    output [..., H, W, 1]. kh*W/kw times the conv's FLOPs, but on matrix units: a one-channel
    13 x 63 conv cannot use them otherwise.
    """
    kh, kw = kernel.shape[:2]
    if kernel.shape[2:] != (1, 1) or x.shape[-1] != 1:
        raise ValueError(f"toeplitz_conv1 needs one channel in and out, got x {x.shape}, kernel {kernel.shape}")
    h, w = x.shape[-3], x.shape[-2]
    (top, bottom), (left, _) = _pad(kh), _pad(kw)
    k = jnp.asarray(kernel)[..., 0, 0].astype(x.dtype)  # [kh, kw] (kernel may be a numpy array)
    d = jnp.arange(w)[:, None] - jnp.arange(w)[None, :] + left  # tap index of input col c' -> output col c
    t = jnp.where((d >= 0) & (d < kw), k[:, jnp.clip(d, 0, kw - 1)], 0)  # [kh, W, W]
    t = jnp.transpose(t, (1, 0, 2)).reshape(w, kh * w)  # [W, kh*W]
    xp = jnp.pad(x[..., 0], [(0, 0)] * (x.ndim - 3) + [(top, bottom), (0, 0)])  # [..., H+kh-1, W]
    y = (xp @ t).reshape(xp.shape[:-1] + (kh, w))  # [..., H+kh-1, kh, W]
    out = sum(y[..., i:i + h, i, :] for i in range(kh))
    return out[..., None]


class Conv1Toeplitz(nn.Module):
    """``conv(1, kernel)`` (no bias) computed by ``toeplitz_conv1``; the same parameters ("kernel",
    [kh, kw, 1, 1]) as the ``nn.Conv`` it replaces, so checkpoints load into either."""

    kernel_size: tuple[int, int]
    dtype: Any = jnp.float32
    kernel_init: Any = conv_init

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", self.kernel_init, (*self.kernel_size, 1, 1), jnp.float32)
        return toeplitz_conv1(x.astype(self.dtype), kernel)


def alive_init(key, shape, dtype=jnp.float32):
    """Positive weights (a mean with +-50 % noise) for a very narrow layer that reads ReLU outputs
    and feeds a ReLU: with random-sign weights all of its few units often start dead (the
    originals' 1-channel GN head and 3-unit DIPN decoder layer die for ~1/4 of the seeds)."""
    fan_in = math.prod(shape[:-1])
    # drawn flat and reshaped, as in variance_scaling (same numbers, faster compile)
    noise = jax.random.uniform(key, (math.prod(shape),), dtype, -1.0, 1.0).reshape(shape)
    return (1.0 + 0.5 * noise) / fan_in


class MLP(nn.Module):
    """Dense layers with ReLU after each one except (optionally) the last.

    Hidden layers of at most ``alive_width`` units that read a ReLU output get ``alive_init``.
    """

    features: Sequence[int]
    relu_last: bool = True
    alive_width: int = 4
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        n = len(self.features)
        for i, f in enumerate(self.features):
            relu = i < n - 1 or self.relu_last
            init = alive_init if (relu and i > 0 and f <= self.alive_width) else lecun_normal
            x = nn.Dense(f, dtype=self.dtype, kernel_init=init, name=f"fc{i}")(x)
            if relu:
                x = nn.relu(x)
        return x


def count_params(tree: Any) -> int:
    """Number of scalars in a params pytree."""
    return int(sum(x.size for x in jax.tree.leaves(tree)))
