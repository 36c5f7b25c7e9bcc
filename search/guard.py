"""Work that only some episodes need: ``lax.cond`` when it can skip, a select when vmapped.

``jax.lax.cond`` skips the branch it does not take only while its predicate is unbatched. Under
``vmap`` with a per-episode predicate it becomes a select of both branches, and its batching rule
first broadcasts every operand over the batch, the nets' parameters included: each convolution
then has a per-episode kernel (a grouped convolution with one group per episode, which a GPU
runs about once per episode). ``when`` keeps ``lax.cond`` where it can skip and otherwise
computes the branch once for the batch, with unbatched operands left unbatched, and selects.
(Deciding this in Python would not do: inside a loop body a ``vmap`` is applied to the traced
body afterwards, so ``when`` is a ``custom_vmap`` whose batching rule makes the choice.)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp


def when(pred: jax.Array, fn: Callable[..., Any], *args) -> Any:
    """``fn(*args)`` where ``pred`` [] bool holds, zeros of its structure where it does not.

    Unbatched: ``lax.cond`` (the work is skipped). Under ``vmap`` (a ``custom_vmap`` rule, so it
    holds inside loop bodies too): ``fn`` vmapped over the operands that are batched only, then
    a select on a batched ``pred`` (``lax.cond`` on an unbatched one): the result ``lax.cond``
    would give, without broadcasting ``fn``'s unbatched operands (parameters, constants) over
    the batch first. ``fn``'s closed-over values are made explicit operands for this."""
    flat, in_tree = jax.tree.flatten(args)
    closed, out_shape = jax.make_jaxpr(lambda *xs: fn(*jax.tree.unflatten(in_tree, xs)), return_shape=True)(*flat)
    jaxpr, consts = closed.jaxpr, list(closed.consts)
    shapes, out_tree = jax.tree.flatten(out_shape)
    n = len(consts)

    def run(*xs):
        return jax.core.eval_jaxpr(jaxpr, xs[:n], *xs[n:])

    def zeros(lead=()):
        return [jnp.zeros(lead + s.shape, s.dtype) for s in shapes]

    @jax.custom_batching.custom_vmap
    def guarded(p, xs):
        return jax.lax.cond(p, lambda: run(*xs), zeros)

    @guarded.def_vmap
    def _rule(axis_size, in_batched, p, xs):
        p_batched, xs_batched = in_batched
        axes = [0 if b else None for b in xs_batched]
        every = lambda: jax.vmap(run, in_axes=axes, axis_size=axis_size)(*xs)
        if not p_batched:
            return jax.lax.cond(p, every, lambda: zeros((axis_size,))), [True] * len(shapes)
        outs = every()
        sel = [jnp.where(p.reshape(p.shape + (1,) * (o.ndim - 1)), o, jnp.zeros_like(o)) for o in outs]
        return sel, [True] * len(shapes)

    return jax.tree.unflatten(out_tree, guarded(jnp.asarray(pred), consts + flat))
