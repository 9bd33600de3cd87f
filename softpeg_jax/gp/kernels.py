"""Squared-exponential (ARD) kernel and the masked, jittered Gram matrix.

All functions are pure, compute in the dtype of their inputs and are written
for a single output; lift them with ``vmap`` over outputs / sessions.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.scipy.linalg import solve_triangular

__all__ = [
    "default_jitter",
    "scaled_sq_dist",
    "se_kernel",
    "masked_gram",
    "symmetrise",
    "chol_solve",
    "small_cholesky",
    "small_chol_solve",
    "small_solve_lower",
    "UNROLL_MAX",
    "unroll_max",
]

# Largest matrix order factorised by the unrolled, fusible code below instead of
# the LAPACK / cuSOLVER call (the D x D systems of moment matching, the policy
# and the reward have D <= 8). Measured on an H100 (rollout value-and-gradient,
# N = 330, batch 60): the low-dim rollout (orders <= 3) runs 1.56x faster
# unrolled (30.4 vs 47.3 ms; compile 12.4 vs 9.6 s), the full-dim one (orders
# 6 and 8) no faster (169 vs 168 ms) but compiles 4.8x slower (76 vs 16 s).
# On XLA:CPU the library call is as fast and the unrolled graph compiles 3-4x
# slower. So ``None`` (the default) means 4 on GPU and 0 elsewhere. Read at
# trace time (call ``jax.clear_caches()`` after changing it).
UNROLL_MAX = None


def unroll_max() -> int:
    """The effective ``UNROLL_MAX`` (resolves ``None`` by the default backend)."""
    if UNROLL_MAX is not None:
        return int(UNROLL_MAX)
    return 4 if jax.default_backend() == "gpu" else 0


def default_jitter(dtype) -> float:
    """Relative diagonal jitter for Cholesky factorisations of Gram matrices.

    ``1e-8`` (times the signal variance) in float64, ``1e-5`` in float32.
    """
    return 1e-8 if jnp.dtype(dtype) == jnp.float64 else 1e-5


def symmetrise(a: jnp.ndarray) -> jnp.ndarray:
    """``(a + aᵀ) / 2`` over the last two axes."""
    return 0.5 * (a + jnp.swapaxes(a, -1, -2))


def scaled_sq_dist(x1: jnp.ndarray, x2: jnp.ndarray, lengthscales: jnp.ndarray) -> jnp.ndarray:
    """Squared Mahalanobis distances ``Σ_d ((x1_id - x2_jd) / ℓ_d)²``.

    Args:
      x1: (N, D) inputs. x2: (M, D) inputs. lengthscales: (D,) ℓ (input units).
    Returns:
      (N, M) non-negative distances (difference form: exact, never negative).
    """
    diff = (x1[:, None, :] - x2[None, :, :]) / lengthscales
    return jnp.sum(diff * diff, axis=-1)


def se_kernel(x1, x2, lengthscales, signal_var) -> jnp.ndarray:
    """ARD squared-exponential kernel ``s² exp(-½ (x-x')ᵀ Λ⁻¹ (x-x'))``, Λ = diag(ℓ²).

    Args:
      x1: (N, D). x2: (M, D). lengthscales: (D,). signal_var: () s².
    Returns:
      (N, M) kernel matrix.
    """
    return signal_var * jnp.exp(-0.5 * scaled_sq_dist(x1, x2, lengthscales))


def masked_gram(X, mask, lengthscales, signal_var, noise_var, jitter=None) -> jnp.ndarray:
    """Masked training Gram matrix ``K + σ²I`` (+ jitter) for a fixed-size buffer.

    Rows/columns of masked (invalid) entries are zeroed and their diagonal is
    exactly 1, so the valid block equals the unmasked Gram matrix of the valid
    rows and the masked block contributes ``log 1 = 0`` to log-determinants.
    Masked inputs are replaced by 0 before use (they may hold garbage/NaN).

    Args:
      X: (N, D) inputs. mask: (N,) bool, True = valid row.
      lengthscales: (D,). signal_var: () s². noise_var: () σ².
      jitter: relative jitter (times s²); default ``default_jitter(dtype)``.
    Returns:
      (N, N) symmetric positive-definite matrix.
    """
    if jitter is None:
        jitter = default_jitter(X.dtype)
    Xs = jnp.where(mask[:, None], X, jnp.zeros_like(X))
    K = se_kernel(Xs, Xs, lengthscales, signal_var)
    mm = mask[:, None] & mask[None, :]
    K = jnp.where(mm, K, jnp.zeros_like(K))
    diag = jnp.where(mask, noise_var + jitter * signal_var, jnp.ones_like(mask, dtype=K.dtype))
    return K + jnp.diag(diag)


def small_cholesky(A: jnp.ndarray) -> jnp.ndarray:
    """Lower Cholesky factor of SPD ``A`` (..., n, n).

    For n <= ``UNROLL_MAX`` the column algorithm is unrolled into elementwise
    ops over the batch axes (fusible, exact same arithmetic as the textbook
    algorithm; a non-PD input gives NaN like ``jnp.linalg.cholesky``); larger n
    use ``jnp.linalg.cholesky``. Reads only the lower triangle.
    """
    n = A.shape[-1]
    if n > unroll_max():
        return jnp.linalg.cholesky(A)
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        d = A[..., j, j]
        for k in range(j):
            d = d - L[j][k] * L[j][k]
        d = jnp.sqrt(d)
        L[j][j] = d
        for i in range(j + 1, n):
            v = A[..., i, j]
            for k in range(j):
                v = v - L[i][k] * L[j][k]
            L[i][j] = v / d
    zero = jnp.zeros_like(A[..., 0, 0])
    rows = [jnp.stack([L[i][j] if j <= i else zero for j in range(n)], axis=-1) for i in range(n)]
    return jnp.stack(rows, axis=-2)


def small_solve_lower(L: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """``L⁻¹ b`` for lower-triangular L (n, n), b (n,) or (n, K): unrolled forward
    substitution for n <= :func:`unroll_max`, else ``solve_triangular``."""
    n = L.shape[-1]
    if n > unroll_max():
        return solve_triangular(L, b, lower=True)
    y = []
    for i in range(n):
        v = b[i]
        for k in range(i):
            v = v - L[i, k] * y[k]
        y.append(v / L[i, i])
    return jnp.stack(y, axis=0)


def small_chol_solve(L: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """``chol_solve`` for a factor from :func:`small_cholesky`: unrolled forward
    and back substitution for n <= :func:`unroll_max` (L (n, n); b (n,) or (n, K)),
    else :func:`chol_solve`."""
    n = L.shape[-1]
    if n > unroll_max():
        return chol_solve(L, b)
    y = small_solve_lower(L, b)
    x = [None] * n
    for i in reversed(range(n)):  # Lᵀ x = y
        v = y[i]
        for k in range(i + 1, n):
            v = v - L[k, i] * x[k]
        x[i] = v / L[i, i]
    return jnp.stack(x, axis=0)


def chol_solve(L: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Solve ``(L Lᵀ) x = b`` with two triangular solves.

    L: (N, N) lower Cholesky factor; b: (N,) or (N, K). (Used instead of
    ``jax.scipy.linalg.cho_solve``, whose reverse-mode derivative w.r.t. the
    factor is ~100× slower on XLA CPU.)
    """
    y = solve_triangular(L, b, lower=True)
    return solve_triangular(L, y, lower=True, trans=1)
