"""The generic PILCO learner: buffer, guards, JAX trials vmapped over sessions, and a
small pendulum swing-up (examples/pendulum_swingup.py) that must learn."""

import importlib.util
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softpeg_jax.gp import GPFitConfig, TrigInputs, make_gp_model
from softpeg_jax.pilco import (
    LearnerConfig, PolicyOptConfig, RestartDistribution, Task, guarded_fit, guarded_improve, make_jax_trial,
    make_learner,
)
from softpeg_jax.policy import PolicySpec, init_policy

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _example(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_buffer_masks_non_finite_rows_and_replaces_the_oldest_rollout():
    learner = make_learner(LearnerConfig(state_dim=2, action_dim=1, horizon=3, max_rollouts=2))
    task = Task(jnp.zeros(2), jnp.eye(2), jnp.zeros(2), jnp.ones(2))
    state = learner.init(jax.random.PRNGKey(0), task)
    xs = jnp.arange(8.0).reshape(4, 2)
    us = jnp.ones((3, 1))
    state = learner.add_rollout(state, xs, us)
    state = learner.add_rollout(state, xs.at[2, 0].set(jnp.nan), 2 * us)
    assert np.asarray(state.buffer.mask).tolist() == [True] * 3 + [True, False, False]
    np.testing.assert_allclose(state.buffer.targets[:3], np.diff(np.asarray(xs), axis=0))
    assert np.all(np.isfinite(np.asarray(state.buffer.inputs)))
    state = learner.add_rollout(state, xs + 1, 3 * us)  # third rollout: slot 0 again
    np.testing.assert_allclose(state.buffer.inputs[:3, 2], 3.0)
    assert int(state.n_rollouts) == 3
    with pytest.raises(ValueError, match=r"states \(T\+1, D\)"):
        learner.add_rollout(state, xs[:3], us)
    with pytest.raises(ValueError, match="task.target"):
        learner.init(jax.random.PRNGKey(0), task._replace(target=jnp.zeros(3)))


def test_non_finite_fit_and_policy_keep_the_previous_ones():
    X = jnp.asarray(np.random.default_rng(0).normal(size=(6, 3)))
    Y = X[:, :2] * 0.1
    mask = jnp.ones(6, bool)
    prev = make_gp_model(X, Y, mask, jnp.ones((2, 3)), jnp.ones(2), jnp.full(2, 0.1))
    cfg = GPFitConfig(n_restarts=1, n_steps=5)
    fit = jax.jit(lambda X: guarded_fit(jax.random.PRNGKey(0), X, Y, mask, cfg, prev))  # traced: no value check
    model, ok = fit(X)
    assert bool(ok)
    model, ok = fit(X.at[0, 0].set(jnp.inf))
    assert not bool(ok)
    np.testing.assert_array_equal(model.beta, prev.beta)
    spec = PolicySpec(state_dim=2, n_basis=3)
    p0 = init_policy(jax.random.PRNGKey(1), spec, jnp.zeros(2), jnp.eye(2))
    bad = prev._replace(beta=prev.beta.at[0, 0].set(jnp.nan))
    opt = PolicyOptConfig(n_steps=3, n_restarts=2, horizon=3)
    improve = jax.jit(lambda model: guarded_improve(jax.random.PRNGKey(2), model, spec, jnp.zeros(2),
                                                    0.1 * jnp.eye(2), jnp.zeros(2), jnp.ones(2), opt, p0))
    params, predicted, ok = improve(bad)
    assert not bool(ok)
    for a, b in zip(params, p0):
        np.testing.assert_array_equal(a, b)


# --------------------------------------------------------------------------- JAX pendulum, vmapped sessions

DT, U_MAX = 0.1, 2.5


def pendulum_step(x, u, key):
    """x = [θ̇, θ]; Euler substeps of (l²/3) θ̈ = u − 0.01 θ̇ − (g l/2) sin θ (m = l = 1)."""
    def f(x, _):
        ddth = 3.0 * (u[0] - 0.01 * x[0] - 4.905 * jnp.sin(x[1]))
        return x + DT / 10 * jnp.array([ddth, x[0]]), None
    x, _ = jax.lax.scan(f, x, None, length=10)
    return x + 0.01 * jax.random.normal(key, (2,), x.dtype)


def test_jax_trials_vmap_over_sessions_and_learn():
    T = 12
    cfg = LearnerConfig(state_dim=2, action_dim=1, horizon=T, max_rollouts=4, u_max=(U_MAX,), n_basis=5,
                        inputs=TrigInputs(2, (1,), gp_idx=(0, 2, 3), policy_idx=(0, 2, 3)),
                        gp=GPFitConfig(n_restarts=1, n_steps=40),
                        opt=PolicyOptConfig(n_steps=40, n_restarts=1, learning_rate=0.1))
    learner = make_learner(cfg)
    task = Task(jnp.zeros(2), 0.01 * jnp.eye(2), jnp.array([0.0, 0.0, 0.0, -1.0]), jnp.array([0.0, 0.0, 4.0, 4.0]),
                RestartDistribution(centre_cov=0.1 * jnp.eye(3), lengthscales=jnp.array([1.0, 0.7, 0.7])))
    trials = make_jax_trial(learner, lambda k: 0.1 * jax.random.normal(k, (2,)), pendulum_step)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    train = jax.jit(jax.vmap(lambda k: trials.train(k, task, 1, 3)))
    state, log = train(keys)
    assert log.real_return.shape == (2, 3) and log.final_state.shape == (2, 3, 2)
    assert np.asarray(state.n_rollouts).tolist() == [4, 4]
    assert np.all(np.asarray(state.buffer.mask))
    assert np.all(np.asarray(log.gp_ok)) and np.all(np.asarray(log.policy_ok))
    assert np.all(np.isfinite(np.asarray(log.predicted_return)))
    # a random-action trial from the same start, for comparison
    s0 = learner.init(keys[0], task)
    random_ret = np.mean([float(learner.episode_return(trials.episode(s0, k, True)[0], task))
                          for k in jax.random.split(jax.random.PRNGKey(5), 4)])
    assert np.all(np.asarray(log.real_return)[:, -1] > 2 * random_ret)
    assert np.all(np.asarray(log.predicted_return)[:, -1] > 2 * random_ret)


def test_small_pendulum_example_learns():
    ex, cartpole = _example("pendulum_swingup"), _example("cartpole")
    for bad in (0, 1.5, True):  # before anything is built
        for main in (ex.main, cartpole.main):
            with pytest.raises(ValueError, match="seeds"):
                main(seeds=bad)
    # two sessions, each improvement one vmapped call
    log = ex.main(trials=2, horizon=12, seed=0, seeds=2, verbose=False, n_basis=5, gp_steps=40, opt_steps=40,
                  opt_restarts=1)
    assert len(log) == 2 and all(r["real"].shape == (2,) and np.all(np.isfinite(r["predicted"])) for r in log)
    assert [r["first"] is None or 1 <= r["first"] <= 2 for r in ex.summary(log)] == [True, True]
    assert log[-1]["real"][0] > log[0]["real"][0] or log[-1]["real"][0] > 1.0


def test_trials_to_solve_first_trial_and_whether_it_stays():
    from softpeg_jax.pilco import trials_to_solve

    solved = [[False, True, False], [True, True, False], [True, False, False]]  # (trials, sessions)
    assert trials_to_solve(solved) == [(2, True), (1, False), (None, False)]
    with pytest.raises(ValueError, match=r"\(trials, sessions\)"):
        trials_to_solve([True, False])
