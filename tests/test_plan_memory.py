"""search/plan_memory.py: the plan batch fitted to the device from XLA's memory plan, and the
out-of-memory message."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from search.episode_runner import over_episodes
from search.plan_memory import PlanFit, chunk_that_fits, compile_plan, describe, even_chunk, explain_oom


def test_chunk_that_fits():
    mib = 2**20
    assert chunk_that_fits(100 * mib, 0, 8, 2048 * mib) == 0  # 800 MiB of 1 GiB allowed: all at once
    assert chunk_that_fits(100 * mib, 0, 20, 2048 * mib) == 10
    assert chunk_that_fits(100 * mib, 24 * mib, 20, 2048 * mib) == 10  # 1000 MiB of room -> 10
    assert chunk_that_fits(100 * mib, 25 * mib, 20, 2048 * mib) == 9
    assert chunk_that_fits(5000 * mib, 0, 20, 2048 * mib) == 1  # never below one episode
    assert chunk_that_fits(0, 0, 20, 2048 * mib) == 0  # nothing measured: as before (all)


def test_even_chunk_keeps_the_chunks_and_drops_the_padding():
    assert even_chunk(37, 50) == 25 and even_chunk(27, 50) == 25 and even_chunk(20, 50) == 17
    assert even_chunk(33, 66) == 33 and even_chunk(1, 50) == 1 and even_chunk(4, 12) == 4
    assert even_chunk(0, 50) == 0 and even_chunk(60, 50) == 60  # all at once: kept
    for k in range(1, 51):
        e = even_chunk(k, 50)
        assert e <= k and -(-50 // e) == -(-50 // k)


def _episode(w, x):  # a decision with scratch that grows with the episodes planned together
    y = jnp.tanh(x[:, None] * w[None, :])  # [256, 256]
    return {"y": jnp.sum(jnp.sin(y @ y), axis=0)}


def _build_and_args(e: int):
    axes = (None, 0)
    w = jnp.linspace(-1.0, 1.0, 256)
    x = jnp.asarray(np.random.default_rng(0).normal(size=(e, 256)), jnp.float32)
    acting = jnp.ones((e,), bool)
    build = lambda k: jax.jit(over_episodes(_episode, axes, k))  # noqa: E731
    return build, (w, x, acting)


def test_compile_plan_on_cpu_keeps_one_episode_at_a_time():
    build, args = _build_and_args(4)
    _, fit = compile_plan(build, args, -1, 4)
    assert fit == PlanFit(1)
    _, fit = compile_plan(build, args, 3, 4, backend="gpu")  # an explicit plan batch is kept
    assert fit == PlanFit(3)


def test_compile_plan_fits_the_chunk_to_the_device():
    """With a device of a given size the chunk is the most one-episode scratches that fit in half
    of it; the decisions are those of planning all episodes at once."""
    e = 12
    build, args = _build_and_args(e)
    one = build(1).lower(*args).compile().memory_analysis()
    assert one.temp_size_in_bytes > 0
    fixed = one.argument_size_in_bytes + one.output_size_in_bytes
    device = int((4 * one.temp_size_in_bytes + fixed) / 0.5) + 1  # room for exactly 4 episodes
    compiled, fit = compile_plan(build, args, -1, e, backend="gpu", device_bytes=device)
    assert fit.plan_batch == 4 and fit.episode_bytes == one.temp_size_in_bytes and fit.device_bytes == device
    want = build(0)(*args)["y"]
    np.testing.assert_allclose(np.asarray(compiled(*args)["y"]), np.asarray(want), rtol=1e-5, atol=1e-5)
    assert "4 episodes per chunk" in describe(fit, e)
    room5 = int((5 * one.temp_size_in_bytes + fixed) / 0.5) + 1  # 5 fit: 12 episodes in 3 chunks of 4
    fit5 = compile_plan(build, args, -1, e, backend="gpu", device_bytes=room5)[1]
    assert (fit5.plan_batch, fit5.most) == (4, 5) and "5 fit, evened to 3 chunks" in describe(fit5, e)
    _, fit = compile_plan(build, args, -1, e, backend="gpu", device_bytes=1000 * device)
    assert fit.plan_batch == 0 and describe(fit, e).startswith(f"planning all {e} episodes at once")
    _, fit = compile_plan(build, args, -1, e, backend="gpu", device_bytes=1)
    assert fit.plan_batch == 1


def test_explain_oom_names_the_flags_and_keeps_other_errors():
    with pytest.raises(MemoryError, match="--plan-batch") as info:
        with explain_oom(0, 300):
            raise RuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 118.67GiB")
    assert "all 300 episodes at once" in str(info.value) and "--gn-rotation-batch" in str(info.value)
    assert isinstance(info.value.__cause__, RuntimeError)
    with pytest.raises(ValueError, match="unrelated"):
        with explain_oom(4, 300):
            raise ValueError("unrelated")


def test_tail_chunk_quarters_while_the_running_fit():
    from search.plan_memory import tail_chunk
    assert [tail_chunk(30, n) for n in (30, 8, 7, 2, 1)] == [30, 30, 7, 7, 1]
    assert [tail_chunk(64, n) for n in (17, 16, 4, 3, 1)] == [64, 16, 4, 4, 1]
    assert tail_chunk(3, 1) == 3 and tail_chunk(4, 1) == 1 and tail_chunk(1, 1) == 1
    assert tail_chunk(32, 0) == 32  # nothing running: no new compile


def test_tail_sizes_are_every_chunk_tail_chunk_can_ask_for():
    from search.plan_memory import tail_chunk, tail_sizes

    for full in (1, 3, 4, 30, 33, 64):
        asked = {tail_chunk(full, n) for n in range(1, full + 1)} - {full}
        assert sorted(asked, reverse=True) == tail_sizes(full), full
    assert tail_sizes(30) == [7, 1] and tail_sizes(64) == [16, 4, 1] and tail_sizes(3) == []


def test_tail_chunks_ahead_never_wait_for_a_compile():
    """Ahead, a chunk still compiling is not waited for: the smallest compiled chunk that holds the
    running episodes plans; once compiled, the small one does. Not ahead, it compiles when wanted."""
    import threading

    from search.plan_memory import TailChunks

    gate, built = threading.Event(), []

    class Slow:
        def __init__(self, k):
            self.k = k

        def lower(self, *args):
            return self

        def compile(self):
            built.append(self.k)
            gate.wait(10)  # the background compile of the tail ends when the test says
            return f"compiled {self.k}"

    tails = TailChunks(Slow, 16, "compiled 16", ahead=True)
    tails.start((), 16)
    assert tails.get(3, (), 16) == (16, "compiled 16", 0.0)  # chunk 4 wanted, still compiling
    gate.set()
    tails.finish(wait=True)
    assert tails.get(3, (), 16) == (4, "compiled 4", 0.0) and set(tails.background_s) <= {4, 1}
    now = TailChunks(Slow, 16, "compiled 16", ahead=False)
    now.start((), 16)  # does nothing when not ahead
    size, compiled, dt = now.get(1, (), 16)
    assert (size, compiled) == (1, "compiled 1") and dt >= 0.0
