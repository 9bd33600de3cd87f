"""Sparse GP (VFE, FITC): the exact GP when the inducing inputs are the data, moment
matching at a Gaussian input against Monte Carlo, the fit and the learner with it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

from softpeg_jax.gp import (  # noqa: E402
    GPFitConfig, SparseGPConfig, fit_gp, gp_moments, make_gp_model, nlml, select_inducing, se_kernel,
    sparse_gp_model, sparse_nlml,
)


def _data(n=20, d=3, e=2, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-3.0, 3.0, (n, d))
    Y = np.stack([np.sin(X[:, 0]) + 0.5 * X[:, 1], np.cos(X[:, 1] * X[:, 2])][:e], axis=1)
    Y = Y + 0.05 * rng.standard_normal(Y.shape)
    ell = np.array([[1.2, 0.9, 1.5], [0.8, 1.1, 1.0]])[:e, :d]
    return jnp.asarray(X), jnp.asarray(Y), ell, np.array([1.0, 0.7])[:e], np.array([0.01, 0.02])[:e]


@pytest.mark.parametrize("method", ["vfe", "fitc"])
def test_inducing_at_the_data_is_the_exact_gp(method):
    X, Y, ell, sf2, sn2 = _data()
    mask = jnp.ones(X.shape[0], bool).at[-3:].set(False)  # masked rows count in neither
    exact = make_gp_model(X, Y, mask, ell, sf2, sn2)
    sparse = sparse_gp_model(X, Y, mask, X, mask, ell, sf2, sn2, method=method, jitter=1e-13)
    m = jnp.array([0.3, -0.2, 0.5])
    s = jnp.array([[0.4, 0.1, 0.0], [0.1, 0.3, 0.05], [0.0, 0.05, 0.2]])
    for a, b in zip(gp_moments(exact, m, s), gp_moments(sparse, m, s)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=1e-8)
    # the objective is the exact NLML there (VFE: the trace term vanishes)
    for k in range(2):
        v_exact = nlml(X, Y[:, k], mask, ell[k], sf2[k], sn2[k])
        v_sparse = sparse_nlml(X, Y[:, k], mask, X, mask, ell[k], sf2[k], sn2[k], method, 1e-13)
        np.testing.assert_allclose(float(v_sparse), float(v_exact), rtol=0, atol=1e-6)


@pytest.mark.parametrize("method", ["vfe", "fitc"])
def test_moments_at_a_gaussian_input_match_monte_carlo(method):
    X, Y, ell, sf2, sn2 = _data(n=60)
    mask = jnp.ones(60, bool)
    Z, z_mask = select_inducing(jax.random.PRNGKey(1), X, mask, 12)
    model = sparse_gp_model(X, Y, mask, Z, z_mask, ell, sf2, sn2, method=method)
    m = jnp.array([0.5, -0.4, 0.2])
    s = jnp.array([[0.3, 0.1, 0.0], [0.1, 0.25, -0.05], [0.0, -0.05, 0.2]])
    mean, cov, io = gp_moments(model, m, s)

    xs = jax.random.multivariate_normal(jax.random.PRNGKey(2), m, s, (200_000,))

    def pred(x):  # the sparse predictive at a point: mean k_xZ β, latent variance s² − k iK k
        k = jax.vmap(lambda l_, s_: se_kernel(model.X, x[None], l_, s_)[:, 0])(model.lengthscales, model.signal_var)
        return (jnp.sum(k * model.beta, 1) + model.y_mean,
                model.signal_var - jnp.einsum("ei,eij,ej->e", k, model.iK, k))

    mu, var = jax.vmap(pred)(xs)
    mc_mean = mu.mean(0)
    mc_cov = jnp.cov(mu.T) + jnp.diag(var.mean(0))
    mc_io = jnp.linalg.solve(s, ((xs - xs.mean(0)).T @ (mu - mc_mean)) / xs.shape[0])
    se = np.sqrt(np.diag(np.asarray(cov)) / xs.shape[0])  # standard error of the mean
    np.testing.assert_allclose(np.asarray(mean), np.asarray(mc_mean), atol=float(5 * se.max()))
    np.testing.assert_allclose(np.asarray(cov), np.asarray(mc_cov), atol=0.02 * float(np.max(np.abs(cov))))
    np.testing.assert_allclose(np.asarray(io), np.asarray(mc_io), atol=0.02 * float(np.max(np.abs(io))) + 1e-3)
    assert np.all(np.asarray(var) > -1e-10)  # a valid posterior variance everywhere


def test_select_inducing_takes_valid_rows():
    X = jnp.arange(20.0).reshape(10, 2)
    mask = jnp.array([True, False] * 5)
    Z, zm = select_inducing(jax.random.PRNGKey(0), X, mask, 3)
    assert Z.shape == (3, 2) and bool(jnp.all(zm))
    assert set(np.asarray(Z[:, 0]).tolist()) <= {0.0, 4.0, 8.0, 12.0, 16.0}
    Z, zm = select_inducing(jax.random.PRNGKey(0), X, mask, 12)  # more than the rows: padded, masked
    assert Z.shape == (12, 2) and int(jnp.sum(zm)) == 5
    assert sorted(np.asarray(Z[zm][:, 0]).tolist()) == [0.0, 4.0, 8.0, 12.0, 16.0]


def test_bad_sparse_config_raises():
    with pytest.raises(ValueError, match="n_inducing"):
        SparseGPConfig(n_inducing=0)
    with pytest.raises(ValueError, match="method"):
        SparseGPConfig(method="dtc2")
    with pytest.raises(ValueError, match="sparse"):
        GPFitConfig(sparse="vfe")
    with pytest.raises(ValueError, match="n_inducing"):
        select_inducing(jax.random.PRNGKey(0), jnp.zeros((4, 2)), jnp.ones(4, bool), 0)


def test_sparse_fit_with_every_row_inducing_is_the_exact_fit():
    # M >= the valid rows: Z is all of them, the VFE objective is the exact NLML, and
    # one restart (the default start, no random perturbation) gives the exact fit, up to
    # the inducing jitter (relative 1e-8 on K_ZZ, about 1e-5 of the fitted noise variance)
    X, Y, _, _, _ = _data(n=40, e=1)
    mask = jnp.ones(40, bool).at[34:].set(False)
    cfg = GPFitConfig(n_restarts=1, n_steps=30)
    sparse, info = fit_gp(jax.random.PRNGKey(0), X, Y, mask,
                          GPFitConfig(n_restarts=1, n_steps=30, sparse=SparseGPConfig("vfe", n_inducing=36)))
    exact, exact_info = fit_gp(jax.random.PRNGKey(0), X, Y, mask, cfg)
    assert sparse.X.shape == (36, 3) and int(jnp.sum(sparse.mask)) == 34 and sparse.iK.shape == (1, 36, 36)
    np.testing.assert_allclose(np.asarray(info.nlml), np.asarray(exact_info.nlml), rtol=1e-3)
    np.testing.assert_allclose(np.asarray(sparse.lengthscales), np.asarray(exact.lengthscales), rtol=1e-3)
    m, s = jnp.array([0.2, -0.5, 0.1]), 0.2 * jnp.eye(3)
    for a, b in zip(gp_moments(exact, m, s), gp_moments(sparse, m, s)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-3, atol=1e-5)


def test_learner_with_sparse_dynamics_runs_vmapped_sessions():
    from softpeg_jax.pilco import LearnerConfig, PolicyOptConfig, Task, make_jax_trial, make_learner
    from softpeg_jax.gp import TrigInputs

    def step(x, u, key):  # a damped pendulum, x = [θ̇, θ]
        dth = x[0] + 0.1 * (u[0] - 0.1 * x[0] - 4.9 * jnp.sin(x[1]))
        return jnp.array([dth, x[1] + 0.1 * dth]) + 0.01 * jax.random.normal(key, (2,))

    cfg = LearnerConfig(state_dim=2, action_dim=1, horizon=6, max_rollouts=3, u_max=(2.0,), n_basis=3,
                        inputs=TrigInputs(2, (1,), gp_idx=(0, 2, 3), policy_idx=(0, 2, 3)),
                        gp=GPFitConfig(n_restarts=1, n_steps=5, sparse=SparseGPConfig("fitc", n_inducing=8)),
                        opt=PolicyOptConfig(n_steps=5, n_restarts=1))
    learner = make_learner(cfg)
    task = Task(jnp.zeros(2), 0.01 * jnp.eye(2), jnp.array([0.0, 0.0, 0.0, -1.0]), jnp.array([0.0, 0.0, 4.0, 4.0]))
    trials = make_jax_trial(learner, lambda k: 0.1 * jax.random.normal(k, (2,)), step)
    state, log = jax.jit(jax.vmap(lambda k: trials.train(k, task, 1, 2)))(jax.random.split(jax.random.PRNGKey(0), 2))
    # the second fit has 12 valid rows > 8 inducing inputs: the model holds the 8
    assert state.gp.X.shape == (2, 8, 4) and state.gp.iK.shape == (2, 2, 8, 8)
    assert np.all(np.asarray(state.gp.mask)) and np.all(np.asarray(log.gp_ok)) and np.all(np.asarray(log.policy_ok))
    assert np.all(np.isfinite(np.asarray(log.predicted_return)))
