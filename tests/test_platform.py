"""The CPU workaround of softpeg_jax.platform: no LAPACK custom calls, same numbers."""

import re

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import cho_solve, solve_triangular

import softpeg_jax  # noqa: F401  (installs the lowering)
from softpeg_jax.platform import install_native_cpu_cholesky


def _custom_calls(fn, *args):
    txt = jax.jit(fn).lower(*args).compile().as_text()
    return set(re.findall(r'custom_call_target="([^"]+)"', txt))


def test_batched_cholesky_and_solves_avoid_lapack_and_match_numpy():
    assert install_native_cpu_cholesky()
    rng = np.random.default_rng(0)
    a = rng.normal(size=(4, 3, 7, 7))
    a = a @ np.swapaxes(a, -1, -2) + 7 * np.eye(7)
    b = rng.normal(size=(4, 3, 7, 2))

    def f(a, b):
        L = jnp.linalg.cholesky(a)
        return L, solve_triangular(L, b, lower=True), cho_solve((L, True), b)

    if jax.default_backend() == "cpu":
        calls = _custom_calls(f, a, b)
        assert not any("lapack" in c or "potrf" in c or "trsm" in c for c in calls), calls
    L, y, x = jax.jit(jax.vmap(f))(a, b)
    np.testing.assert_allclose(np.asarray(L), np.linalg.cholesky(a), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(x), np.linalg.solve(a, b), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.einsum("...ij,...jk->...ik", np.asarray(L), np.asarray(y)), b,
                               rtol=1e-10, atol=1e-12)
    # gradients still flow through the native lowering
    g = jax.grad(lambda a: jnp.sum(jnp.linalg.cholesky(a)))(a[0, 0])
    eps = 1e-6
    e = np.zeros((7, 7)); e[2, 1] = e[1, 2] = eps
    fd = (np.sum(np.linalg.cholesky(a[0, 0] + e)) - np.sum(np.linalg.cholesky(a[0, 0] - e))) / (2 * eps)
    np.testing.assert_allclose(np.asarray(g[2, 1] + g[1, 2]), fd, rtol=1e-5)
