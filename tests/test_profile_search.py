"""benchmarks/profile_search.py: its calls per decision are the calls a batched search makes."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from conftest import bench_script

from search.testing import TabularState, make_tabular_problem, tabular_model
from search.tree import SearchConfig, SearchHParams, SearchModel, SearchRoot, pick_from_propose
from search.vft import search_batch


def _module():
    return bench_script("profile_search")


def _counting_model(k: int, log: dict) -> SearchModel:
    """The tabular model with a run-time counter on each of propose, pick and score."""
    tab = tabular_model(k)

    def counted(name, fn):
        def call(*args, **kwargs):
            out = fn(*args, **kwargs)
            leaf = jax.tree.leaves(out)[0]
            jax.debug.callback(lambda x: log.__setitem__(name, log[name] + 1), leaf)
            return out
        return call

    return SearchModel(expand=tab.expand, propose=counted("propose", tab.propose),
                       score=counted("score", tab.score), pick=counted("pick", pick_from_propose(tab.propose)))


def _calls_per_episode(k: int, b: int, iterations: int, depth: int, batch_scores: bool) -> dict[str, float]:
    """Model calls per episode of a counting search of b episodes (a vmapped callback fires once
    per episode, and once per state in a vmapped score)."""
    log = {"propose": 0, "pick": 0, "score": 0}
    cfg = SearchConfig(num_iterations=iterations, max_depth=depth, score_children="visited", rollout_candidates=2,
                       batch_scores=batch_scores)
    root = SearchRoot.make(TabularState(jnp.int32(0)), jnp.float32(0.05))
    roots = jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + jnp.shape(x)), root)
    run = jax.jit(functools.partial(search_batch, _counting_model(k, log), cfg))
    jax.block_until_ready(run(make_tabular_problem(0, k, depth), jax.random.split(jax.random.key(0), b), roots,
                              SearchHParams.vft()))
    jax.effects_barrier()
    return {n: c / b for n, c in log.items()}


def test_calls_per_decision_match_a_batched_search():
    ps = _module()
    iterations, depth = 5, 4
    per_episode = _calls_per_episode(3, 2, iterations, depth, batch_scores=False)
    want = ps.calls_per_decision(iterations, depth)
    assert per_episode == want, (per_episode, want)
    assert want == {"propose": iterations + 1, "pick": 2 * iterations, "score": 4 * iterations}


def test_batched_score_calls_match_a_batched_search():
    """SearchConfig(batch_scores=True): one score call per iteration on score_states states (the
    callback fires once per state, so the states are what is counted)."""
    ps = _module()
    iterations, depth = 5, 4
    per_episode = _calls_per_episode(3, 2, iterations, depth, batch_scores=True)
    want = ps.calls_per_decision(iterations, depth, batch_scores=True)
    assert want["score"] == iterations and ps.score_states(depth, True) == depth
    assert per_episode == dict(want, score=want["score"] * ps.score_states(depth, True)), (per_episode, want)


def test_profile_prints_every_piece(tmp_path, capsys):
    """A tiny profile with the shipped nets: every piece timed, times per decision add up."""
    ps = _module()
    res = ps.main(ps.ProfileArgs(batch_sizes=(1,), iterations=2, num_candidates=4, rollout_candidates=2,
                                 repeats=1, json=str(tmp_path / "p.json")))
    rows = res["rows"]
    whole = [r for r in rows if not r["part"]]
    assert [r["piece"].split(" ")[0] for r in whole] == ["propose", "pick,", "score"]
    assert [r["calls_per_decision"] for r in whole] == [3, 4, 8]
    for r in rows:
        assert r["ms_per_call"] > 0 and np.isfinite(r["ms_per_call"])
        assert abs(r["s_per_decision"] - r["ms_per_call"] / 1e3 * r["calls_per_decision"]) < 1e-9
    assert abs(sum(r["share_of_model"] for r in whole) - 1.0) < 1e-9
    assert "GN map" in capsys.readouterr().out
    assert (tmp_path / "p.json").exists()
