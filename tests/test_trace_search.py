"""benchmarks/trace_search.py: XLA ops traced back to this repository's lines, device time summed."""

from __future__ import annotations

import glob
import inspect
import os

import jax
import jax.numpy as jnp
from conftest import bench_script


def _inner(x):
    return jnp.sin(x) * 2.0


def _outer(x):
    return _inner(x) @ x


def test_op_sources_name_the_project_lines_that_made_each_op():
    mod = bench_script("trace_search")
    text = jax.jit(_outer).lower(jnp.ones((8, 8))).compile().as_text()
    sources = mod.op_sources(text, depth=2)
    line = inspect.getsourcelines(_inner)[1] + 1  # the line of jnp.sin(x) * 2.0
    want = f"_inner@tests/test_trace_search.py:{line} < _outer"
    assert want in set(sources.values()), sorted(set(sources.values()))
    dot_line = inspect.getsourcelines(_outer)[1] + 1
    assert any(v.startswith(f"_outer@tests/test_trace_search.py:{dot_line} < ") for v in sources.values())
    names = mod.op_names(text)
    assert any(n.endswith("/sin") for n in names.values())


def test_device_events_sum_the_ops_of_a_traced_run(tmp_path):
    mod = bench_script("trace_search")
    fn = jax.jit(jax.vmap(_outer))
    x = jnp.ones((4, 64, 64))
    compiled = fn.lower(x).compile()
    jax.block_until_ready(compiled(x))
    with jax.profiler.trace(str(tmp_path)):
        jax.block_until_ready(compiled(x))
    xplane = glob.glob(os.path.join(tmp_path, "**", "*.xplane.pb"), recursive=True)
    assert xplane
    events = mod.device_events(xplane[0])
    ops = {op for op, _ in events}
    sources = mod.op_sources(compiled.as_text(), depth=1)
    assert events and all(s >= 0 for _, s in events)
    assert ops & set(sources), (ops, set(sources))  # the traced ops are the module's instructions
