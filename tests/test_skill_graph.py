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
    # envs 4, 5: friction so high that the righted peg jams in the 0.1 mm slot during insertion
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
    assert np.all(res.stage_success[4:, :4]) and not np.any(res.stage_success[4:, 4])
    assert np.all(res.stage_attempts[4:, 0] == 3) and np.all(res.stage_attempts[4:, 4] >= 2)
    assert np.all(res.stage_finishes[4:, 4] == 0)
    assert np.all(res.final_obs[4:, 1] > -0.014)  # jammed short of the bottom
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


# --------------------------------------------------------------------------- learned graphs
#
# Two sessions x two runs in one compiled program. The "learned" fit blends the scripted
# controller with a TrainedPolicy pytree (through trainer.trained.policy_controller) by a
# per-session weight: the first session is the scripted fit (inserts first try), the second the
# policy alone, whose zero pseudo-targets command nothing, so fit fails every attempt.

from softpeg_jax.envs import PRIMITIVES, default_params  # noqa: E402
from softpeg_jax.envs.learned_graph import make_learned_graph, run_learned_graph  # noqa: E402
from softpeg_jax.envs.skill_graph import graph_horizons, summarise_graph  # noqa: E402


def _factory():
    from softpeg_jax.dims import DimSelection
    from softpeg_jax.trainer.trained import policy_controller
    from softpeg_jax.policy import PolicySpec

    fit = PRIMITIVES["fit"]
    pspec = PolicySpec(state_dim=2, action_dim=1, n_basis=4, u_max=(fit.action_high[0],))
    dims = DimSelection.paper("fit")

    def factory(policies):
        learned = policy_controller(pspec, dims, jnp.asarray(fit.default_action), policies["fit"])
        w = policies["w"]

        def fit_ctrl(obs):
            return w * SCRIPTED["fit"](obs) + (1.0 - w) * learned(obs)[0]

        return {"fit": fit_ctrl, "align": SCRIPTED["align"], "insertion": SCRIPTED["insertion"]}

    return factory, pspec


@pytest.fixture(scope="module")
def learned():
    from softpeg_jax.trainer.trained import TrainedPolicy
    from softpeg_jax.policy import init_policy

    factory, pspec = _factory()
    pol = init_policy(jax.random.PRNGKey(0), pspec, jnp.zeros(2), jnp.eye(2))
    pol = pol._replace(targets=jnp.zeros_like(pol.targets))
    tp = TrainedPolicy(pol, jnp.asarray(PRIMITIVES["fit"].init_mean)[jnp.array([0, 3])], jnp.ones(2))
    policies = {"fit": jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), tp), "w": jnp.array([1.0, 0.0])}
    env = make_peg_env()
    graph = make_learned_graph(env, factory, horizons=graph_horizons(20.0), max_attempts=3)
    p = default_params()
    keys = jax.random.split(jax.random.PRNGKey(1), 4).reshape(2, 2, 2)
    res = run_learned_graph(graph, policies, p, keys)
    return graph, policies, p, keys, jax.tree_util.tree_map(np.asarray, res)


def test_learned_graph_batches_sessions_and_runs(learned):
    graph, _, _, _, res = learned
    assert res.inserted.shape == (2, 2) and res.obs_trace.shape == (2, 2, 3 * 61, 6)
    np.testing.assert_array_equal(res.inserted, [[True, True], [False, False]])
    np.testing.assert_array_equal(res.attempts, [[1, 1], [3, 3]])
    np.testing.assert_array_equal(res.insert_step, [[61, 61], [-1, -1]])  # sum of the horizons
    np.testing.assert_array_equal(res.stage_finishes[0], np.ones((2, 5)))
    # the second session: fit entered on every attempt, never finished; retries back through approach
    np.testing.assert_array_equal(res.stage_attempts[1], [[3, 3, 3, 0, 0]] * 2)
    np.testing.assert_array_equal(res.stage_finishes[1], [[3, 3, 0, 0, 0]] * 2)
    assert graph.horizons == (20, 6, 15, 10, 10) and graph.max_attempts == 3


def test_learned_graph_batch_equals_unbatched_run(learned):
    graph, policies, p, keys, res = learned
    one = jax.tree_util.tree_map(lambda x: x[1], policies)
    single = jax.tree_util.tree_map(np.asarray, jax.jit(graph)(one, p, keys[1, 1]))
    for name in ("inserted", "attempts", "stage_attempts", "stage_finishes", "insert_step", "node_trace"):
        np.testing.assert_array_equal(getattr(single, name), getattr(res, name)[1, 1], err_msg=name)
    np.testing.assert_allclose(single.obs_trace, res.obs_trace[1, 1], rtol=0, atol=1e-9)


def test_summarise_graph(learned):
    from softpeg_jax.stats import wilson_interval

    graph, _, _, _, res = learned
    s = summarise_graph(res, graph.dt)
    assert s["runs"] == 4 and s["inserted"] == 2 and s["success_rate"] == 0.5
    assert s["ci95"] == pytest.approx(list(wilson_interval(2, 4)))
    assert s["mean_attempts"] == 2.0
    assert s["primitive_success"] == {"fit": 0.25, "align": 1.0, "insertion": 1.0}  # fit 2 of 8 entries
    assert s["primitive_counts"]["approach"] == [8, 8]
    assert s["time_to_insertion_s"] == pytest.approx(61 * 0.05)
    assert s["success_per_session"] == [1.0, 0.0]
    none = summarise_graph(jax.tree_util.tree_map(lambda x: x[1:], res), 0.05)
    assert none["time_to_insertion_s"] is None and none["primitive_success"]["align"] is None
    with pytest.raises(ValueError, match="dt"):
        summarise_graph(res, 0.0)


def test_clip_of_a_learned_run(learned, tmp_path):
    from PIL import Image

    from softpeg_jax.render import write_clip

    *_, res = learned
    n = write_clip(str(tmp_path / "run.gif"), res.qpos_trace[0, 0], res.node_trace[0, 0],
                   res.obs_trace[0, 0], stride=6)
    with Image.open(tmp_path / "run.gif") as im:
        assert n == 11 and im.n_frames == 11  # 61 active steps, every 6th


def test_graph_arguments_are_checked():
    env = make_peg_env()
    assert graph_horizons(5.0, (10, 10, 15)) == (20, 6, 10, 10, 15)
    assert graph_horizons(50.0) == (50, 15, 15, 10, 10)
    for bad in (dict(horizons=(20, 6, 15)), dict(horizons=(20, 6, 0, 10, 10)), dict(max_attempts=0)):
        with pytest.raises(ValueError):
            make_learned_graph(env, lambda p: {}, **bad)
    with pytest.raises(ValueError, match="control_hz"):
        graph_horizons(0.0)
    with pytest.raises(ValueError, match="learned"):
        graph_horizons(20.0, (10, 10))
    graph = make_learned_graph(env, lambda p: {})
    with pytest.raises(ValueError, match="sessions, runs"):
        run_learned_graph(graph, {"w": jnp.ones(2)}, None, jnp.zeros((2, 2), jnp.uint32))
    with pytest.raises(ValueError, match="leading session axis"):
        run_learned_graph(graph, {"w": jnp.ones(3)}, None, jnp.zeros((2, 1, 2), jnp.uint32))
