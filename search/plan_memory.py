"""How many episodes an evaluation plans at once on an accelerator, from XLA's own memory plan.

``evaluate.py --plan-batch -1`` (the default) plans one episode after another on a CPU. On a GPU
it used to vmap every episode at once, which is fastest while it fits and a multi-terabyte
allocation when it does not (300 VFT-simple episodes of the one-step planner: 307,200 GN frames of
320 px in one call). ``compile_plan`` instead compiles the decision for one episode per chunk,
reads XLA's scratch memory for it (``compiled.memory_analysis()``), and plans as many episodes per
chunk as fit in ``MEMORY_FRACTION`` of the device: all of them (``vmap``) when they fit, else
``lax.map`` over chunks of that many, evened out (``even_chunk``: as many chunks, no padding);
once few episodes still run, ``tail_chunk`` says how small a chunk plans them (``TailChunks``:
compiled once per size, when first needed or, on an accelerator, ahead in a background thread).
``explain_oom`` turns an out-of-memory error of the planner into one that names the flags that
bound its memory.
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import jax

#: the share of the device's memory the chosen chunk's XLA buffers may take (the rest: the
#: physics and observation arrays, the allocator's fragmentation, and a vmap over k episodes
#: needing more than k times one episode's scratch when XLA picks other kernels)
MEMORY_FRACTION = 0.5


@dataclasses.dataclass(frozen=True)
class PlanFit:
    """What ``compile_plan`` chose: plan_batch (0 = all at once, k = chunks of k), the scratch of
    one episode's decision and the device memory it was fitted to, bytes (0 = not measured), and
    the most episodes per chunk that fit."""

    plan_batch: int
    episode_bytes: int = 0
    device_bytes: int = 0
    most: int = 0  # the most episodes per chunk that fit, before ``even_chunk`` (0 = not measured)


def device_memory_bytes(device: jax.Device | None = None) -> int:
    """The allocator's limit on ``device`` (default: the first), bytes; 0 when the backend does not
    report one (CPU)."""
    device = device or jax.devices()[0]
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    return int((stats or {}).get("bytes_limit", 0))


def chunk_that_fits(episode_bytes: int, fixed_bytes: int, episodes: int, device_bytes: int,
                    fraction: float = MEMORY_FRACTION) -> int:
    """plan_batch for ``episodes`` episodes of ``episode_bytes`` scratch each plus ``fixed_bytes``
    (arguments, outputs) in ``fraction`` of ``device_bytes``: 0 when all fit, else the most that
    fit, at least 1."""
    if episodes <= 0 or episode_bytes <= 0 or device_bytes <= 0:
        return 0
    room = fraction * device_bytes - fixed_bytes
    k = int(room // episode_bytes)
    return 0 if k >= episodes else max(1, k)


def even_chunk(chunk: int, episodes: int) -> int:
    """The smallest chunk that plans ``episodes`` in as many chunks as ``chunk`` does (0 = all at
    once, kept): 50 episodes in chunks of 37 are two chunks, the second 13 episodes and 24 of
    padding; in chunks of 25 the same two chunks compute 50 episodes instead of 74, in less memory."""
    if chunk <= 0 or chunk >= episodes:
        return chunk
    n = -(-episodes // chunk)
    return -(-episodes // n)


def compile_plan(build: Callable[[int], Any], args: tuple, plan_batch: int, episodes: int,
                 backend: str | None = None, device_bytes: int | None = None) -> tuple[Any, PlanFit]:
    """(compiled decision, PlanFit). build(k) -> the jitted decision over all episodes with
    plan_batch k; args: its arguments. plan_batch >= 0 is used as given; -1 means 1 on a CPU and,
    elsewhere, the chunk that fits (one extra compile, of the one-episode chunk, to measure it),
    evened out (``even_chunk``).
    backend, device_bytes: override ``jax.default_backend()`` and ``device_memory_bytes()``."""
    backend = backend or jax.default_backend()
    if plan_batch >= 0 or backend == "cpu":
        k = plan_batch if plan_batch >= 0 else 1
        with explain_oom(k, episodes):
            return build(k).lower(*args).compile(), PlanFit(k)
    with explain_oom(1, episodes):
        probe = build(1).lower(*args).compile()
    mem = probe.memory_analysis()
    device_bytes = device_memory_bytes() if device_bytes is None else device_bytes
    if mem is None or device_bytes == 0:
        return probe, PlanFit(1)
    fixed = int(mem.argument_size_in_bytes + mem.output_size_in_bytes)
    most = chunk_that_fits(int(mem.temp_size_in_bytes), fixed, episodes, device_bytes)
    k = even_chunk(most, episodes)
    fit = PlanFit(k, int(mem.temp_size_in_bytes), device_bytes, most)
    if k == 1:
        return probe, fit
    with explain_oom(k, episodes):
        return build(k).lower(*args).compile(), fit


#: a tail chunk is this many times smaller than the chunk before it
TAIL_FACTOR = 4


def tail_chunk(chunk: int, running: int, factor: int = TAIL_FACTOR) -> int:
    """The chunk to plan ``running`` episodes in, from a full chunk of ``chunk`` episodes: divided by
    ``factor`` while the running episodes fill at most that smaller chunk (chunk 30: 7 for 2-7
    running, 1 for one). A chunk costs the same whatever share of it still runs, so the last
    episodes of an evaluation would otherwise pay for a whole chunk each step."""
    size = chunk
    while size >= factor and 0 < running <= size // factor:
        size //= factor
    return size


def tail_sizes(chunk: int, factor: int = TAIL_FACTOR) -> list[int]:
    """Every smaller chunk ``tail_chunk`` can ask for after a full chunk of ``chunk``, largest first
    (30: [7, 1]; 64: [16, 4, 1])."""
    sizes = []
    while chunk >= factor:
        chunk //= factor
        sizes.append(chunk)
    return sizes


class TailChunks:
    """The compiled decisions of one evaluation by chunk size: the fitted chunk's, then the smaller
    ones of its tail (``tail_chunk``).

    ``ahead=False``: a size is compiled the first time it is wanted, while the episodes wait.
    ``ahead=True`` (an accelerator): ``start`` compiles every size of ``tail_sizes`` in a
    background thread, largest first, while the full chunk plans, and ``get`` takes the smallest
    chunk already compiled that holds the running episodes, never waiting (one H200: a tail chunk
    compiled in 54-59 s and then saved 7.6-8.2 s per step). A failed background compile leaves the
    bigger chunks in use. The decisions are the same whichever chunk plans them.
    """

    def __init__(self, build: Callable[[int], Any], full: int, compiled: Any, ahead: bool,
                 factor: int | None = None):
        self.full, self.ahead = full, ahead
        self.factor = TAIL_FACTOR if factor is None else factor  # read when made, not when defined
        self._build = build
        self._ready: dict[int, Any] = {full: compiled}
        self._thread: threading.Thread | None = None
        self._cancel = threading.Event()  # set by finish: no further size begins compiling
        self.background_s: dict[int, float] = {}  # size -> seconds its background compile took
        self.error: BaseException | None = None

    def start(self, args: tuple, episodes: int) -> None:
        """Begin the background compiles (``ahead`` only; at most once)."""
        sizes = [k for k in tail_sizes(self.full, self.factor) if k not in self._ready]
        if not self.ahead or self._thread is not None or not sizes:
            return

        def compile_all():
            for k in sizes:
                if self._cancel.is_set():
                    return
                t0 = time.perf_counter()
                try:
                    compiled = compile_plan(self._build, args, k, episodes)[0]
                except Exception as err:  # noqa: BLE001 - any failure: keep planning in the bigger chunks
                    self.error = err
                    return
                self._ready[k] = compiled
                self.background_s[k] = time.perf_counter() - t0

        self._thread = threading.Thread(target=compile_all, name="tail-chunk-compile", daemon=True)
        self._thread.start()

    def get(self, running: int, args: tuple, episodes: int) -> tuple[int, Any, float]:
        """(chunk size, its compiled decision, seconds spent compiling it now) for ``running``
        episodes: ``tail_chunk``'s size, compiled now unless ``ahead``; ahead, the smallest
        compiled chunk at least that big."""
        want = tail_chunk(self.full, running, self.factor)
        if want in self._ready:
            return want, self._ready[want], 0.0
        if self.ahead:
            size = min(k for k in list(self._ready) if k >= want)
            return size, self._ready[size], 0.0
        t0 = time.perf_counter()
        self._ready[want] = compile_plan(self._build, args, want, episodes)[0]
        return want, self._ready[want], time.perf_counter() - t0

    def finish(self, wait: bool) -> None:
        """No further background compile begins; ``wait``: wait for the one running (at most one
        compile), so none is cut at the process's exit. An interrupted evaluation does not wait
        (the thread is a daemon)."""
        self._cancel.set()
        if wait and self._thread is not None:
            self._thread.join()


def describe(fit: PlanFit, episodes: int) -> str:
    """One line for the log: how the episodes are planned and why."""
    how = f"all {episodes} episodes at once" if fit.plan_batch == 0 else f"{fit.plan_batch} episodes per chunk"
    if not fit.episode_bytes:
        return f"planning {how}"
    evened = (f"; {fit.most} fit, evened to {-(-episodes // fit.plan_batch)} chunks"
              if 0 < fit.plan_batch < fit.most else "")
    return (f"planning {how} ({fit.episode_bytes / 2**20:.0f} MiB of XLA scratch per episode, "
            f"{MEMORY_FRACTION:.0%} of the device's {fit.device_bytes / 2**30:.1f} GiB{evened})")


def _is_oom(err: BaseException) -> bool:
    return "RESOURCE_EXHAUSTED" in str(err) or "Out of memory" in str(err)


@contextlib.contextmanager
def explain_oom(plan_batch: int, episodes: int) -> Iterator[None]:
    """Re-raise a device out-of-memory error of the planner as a MemoryError naming the flags that
    bound its memory (the original error is its cause)."""
    try:
        yield
    except Exception as err:  # jax.errors.JaxRuntimeError, or XlaRuntimeError on older jax
        if not _is_oom(err):
            raise
        chunk = f"all {episodes} episodes at once" if plan_batch == 0 else f"chunks of {plan_batch} episodes"
        raise MemoryError(
            f"the planner ran out of device memory planning {chunk}. Bound it with --plan-batch K (K episodes "
            f"per chunk; -1 sizes it to the device), --gn-rotation-batch R (GN rotations per pass, e.g. 2 or 4), "
            f"--candidate-batch C (VFT children predicted per chunk, e.g. 4), --no-batch-scores (VFT), or fewer "
            f"--runs / --cases.") from err
