"""Expected saturating reward (Eq. 3) vs Monte Carlo and validation."""

import jax.numpy as jnp
import numpy as np
import pytest

from softpeg_jax.reward import expected_reward, reward


def _mc(m, s, target, W, n=200_000, seed=0):
    rng = np.random.default_rng(seed)
    xs = rng.multivariate_normal(m, s, size=n)
    return np.asarray(reward(jnp.asarray(xs), target, W))


@pytest.mark.parametrize("full_w", [True, False])
def test_expected_reward_vs_monte_carlo(full_w):
    rng = np.random.default_rng(1)
    D = 3
    m = np.array([0.3, -0.2, 0.5])
    A = rng.normal(size=(D, D))
    s = 0.3 * A @ A.T + 0.05 * np.eye(D)
    target = np.array([0.5, 0.0, 0.1])
    if full_w:
        B = rng.normal(size=(D, D))
        W = B @ B.T
    else:
        W = np.array([4.0, 0.0, 1.0])  # singular: one dimension unweighted
    mean, var = expected_reward(m, s, target, W)
    r = _mc(m, s, target, W)
    n = r.size
    se_mean = r.std(ddof=1) / np.sqrt(n)
    assert abs(mean - r.mean()) < 5 * se_mean
    dev2 = (r - r.mean()) ** 2
    assert abs(var - dev2.mean()) < 5 * dev2.std(ddof=1) / np.sqrt(n)


def test_diag_and_full_weights_agree_and_deterministic_limit():
    m = np.array([0.3, -0.2])
    s = np.array([[0.2, 0.05], [0.05, 0.1]])
    t = np.array([1.0, 0.5])
    a = expected_reward(m, s, t, np.array([2.0, 3.0]))
    b = expected_reward(m, s, t, np.diag([2.0, 3.0]))
    np.testing.assert_allclose(a, b, rtol=1e-12)
    mean, var = expected_reward(m, np.zeros((2, 2)), t, np.diag([2.0, 3.0]))
    np.testing.assert_allclose(mean, reward(m, t, np.array([2.0, 3.0])), rtol=1e-10)
    assert abs(var) < 1e-10


def test_expected_reward_validation():
    m, s, t = np.zeros(2), np.eye(2), np.ones(2)
    with pytest.raises(ValueError, match="weights must have shape"):
        expected_reward(m, s, t, np.ones(3))
    with pytest.raises(ValueError, match="target must have shape"):
        expected_reward(m, s, np.ones(3), np.ones(2))
    with pytest.raises(ValueError, match="positive semi-definite"):
        expected_reward(m, s, t, -np.eye(2))
    with pytest.raises(ValueError, match=">= 0"):
        expected_reward(m, s, t, np.array([1.0, -1.0]))
    with pytest.raises(ValueError, match="positive semi-definite"):
        expected_reward(m, -np.eye(2), t, np.ones(2))


def _closed_form_moments(m, s, target, W):
    """E[r], var[r] from |I + sW|^(-1/2) exp(-1/2 d^T W (I + sW)^-1 d): no square root of W."""
    W = jnp.diag(W) if W.ndim == 1 else W
    d = m - target

    def e(Wk):
        M = jnp.eye(m.shape[0]) + s @ Wk
        return jnp.linalg.det(M) ** -0.5 * jnp.exp(-0.5 * d @ Wk @ jnp.linalg.solve(M, d))

    return e(W), e(2.0 * W) - e(W) ** 2


@pytest.mark.parametrize("W", [np.eye(3), np.diag([2.0, 0.0, 1.0]), np.array([2.0, 0.0, 2.0])],
                         ids=["repeated-eigenvalues", "singular-full", "diagonal-with-zero"])
def test_expected_reward_gradient_in_the_weights(W):
    """The weights' derivative is finite and right where W^(1/2)'s (eigh) is not:
    repeated and zero eigenvalues (a client saw NaN for W = I)."""
    import jax

    m, t = jnp.array([0.3, -0.1, 0.2]), jnp.array([0.1, 0.0, -0.2])
    s = jnp.array([[0.1, 0.02, 0.0], [0.02, 0.2, 0.01], [0.0, 0.01, 0.15]])
    for k in (0, 1):  # E[r], var[r]
        g = jax.grad(lambda W: expected_reward(m, s, t, W)[k])(jnp.asarray(W))
        ref = jax.grad(lambda W: _closed_form_moments(m, s, t, W)[k])(jnp.asarray(W))
        assert np.all(np.isfinite(g))
        np.testing.assert_allclose(g, ref, rtol=1e-8, atol=1e-12)
    if W.ndim == 2 and np.all(np.linalg.eigvalsh(W) > 0):  # central differences stay PSD
        h, dW = 1e-6, np.array([[0.3, 0.1, 0.0], [0.1, -0.2, 0.4], [0.0, 0.4, 0.5]])
        fd = (expected_reward(m, s, t, W + h * dW)[0] - expected_reward(m, s, t, W - h * dW)[0]) / (2 * h)
        g = jax.grad(lambda W: expected_reward(m, s, t, W)[0])(jnp.asarray(W))
        np.testing.assert_allclose(np.sum(g * dW), fd, rtol=1e-6)


def test_expected_reward_mean_must_be_a_vector():
    with pytest.raises(ValueError, match=r"m must have shape \(\*,\), got \(1, 2\)"):
        expected_reward(np.zeros((1, 2)), np.eye(2), np.zeros(2), np.ones(2))
