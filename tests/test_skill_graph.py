"""Skill graph: conditions drive transitions, failures go back to the
pre-condition and retry a bounded number of times; pure and vmappable."""

import numpy as np
import pytest
import jax
import jax.numpy as jnp

from softpeg_jax.envs import ORDER, make_peg_env, run_skill_graph
from softpeg_jax.envs.scripted import SCRIPTED, jittered_params, run_scripted

N = 6  # same batch as the CLI test: the compiled program is shared


@pytest.fixture(scope="module")
def graph():
    p = jittered_params(jax.random.PRNGKey(5), N, 0.003)
    # envs 4, 5: friction so high that align cannot right the peg in its horizon
    fr = np.full(N, float(p.friction[0]))
    fr[4:] = 2.0
    p = p.replace(friction=jnp.asarray(fr, p.friction.dtype))
    ok, res = run_scripted(jax.random.PRNGKey(6), N, params=p, return_result=True)
    return np.asarray(ok), jax.tree_util.tree_map(np.asarray, res)


def test_nominal_episodes_insert_first_try(graph):
    ok, res = graph
    assert np.all(ok[:4]) and np.all(res.attempts[:4] == 1)
    assert np.all(res.stage_success[:4])
    np.testing.assert_array_equal(res.stage_attempts[:4], np.ones((4, len(ORDER))))
    # node trace runs the primitives in order with their horizons
    nodes = res.node_trace[0]
    run = nodes[nodes >= 0]
    from softpeg_jax.envs import PRIMITIVES
    expect = np.concatenate([np.full(PRIMITIVES[n].horizon, i) for i, n in enumerate(ORDER)])
    np.testing.assert_array_equal(run, expect)
    assert np.all(res.node_trace[0, len(expect):] == -1)  # frozen once done


def test_failures_retry_then_stop(graph):
    ok, res = graph
    assert not np.any(ok[4:])
    assert np.all(res.attempts[4:] == 3)  # bounded retries
    assert np.all(res.stage_success[4:, :3]) and not np.any(res.stage_success[4:, 3:])
    assert np.all(res.stage_attempts[4:, 0] == 3) and np.all(res.stage_attempts[4:, 3] == 3)
    assert np.all(res.stage_attempts[4:, 4] == 0)
    assert np.all(np.isfinite(res.obs_trace))


def test_missing_controller_raises():
    env = make_peg_env()
    ctrls = {k: v for k, v in SCRIPTED.items() if k != "align"}
    with pytest.raises(ValueError, match="align"):
        run_skill_graph(env, None, jax.random.PRNGKey(0), ctrls)


def test_max_attempts_must_be_a_positive_integer():
    env = make_peg_env()
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="max_attempts"):
            run_skill_graph(env, None, jax.random.PRNGKey(0), SCRIPTED, max_attempts=bad)
