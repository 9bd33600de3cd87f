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
    "chol_inverse",
    "spd_inverse",
    "SWEEP_MAX",
]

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


# Largest order inverted by symmetric sweeps (below); larger orders use a
# Cholesky factorisation and triangular solves. Moment matching and the reward
# invert D x D systems with D <= 8, the RBF policy H x H ones (H = 10).
SWEEP_MAX = 16


@jax.custom_jvp
def spd_inverse(A: jnp.ndarray):
    """Inverse and half log-determinant of symmetric positive-definite ``A``.

    Args:
      A: (..., n, n) SPD (read in full: pass a symmetric matrix).
    Returns:
      ``(A⁻¹ (..., n, n), ½ log|A| (...))``.

    For n <= :data:`SWEEP_MAX` the inverse is n symmetric sweeps (Gauss–Jordan
    elimination of an SPD matrix, no pivoting: the pivots are the Schur
    complements' leading entries, ``L_kk²`` of the Cholesky factor, so the
    accuracy is Cholesky's). Each sweep is a handful of elementwise ops on the
    whole (..., n, n) batch, which XLA fuses: no LAPACK / cuSOLVER / cuBLAS call
    and no small-matrix kernel launches (on a GPU those were a third of the
    rollout's time, see README "Benchmarks"). Larger n: Cholesky and
    :func:`chol_inverse`. A non-PD input gives NaN or inf, as a failed Cholesky.
    The derivative is analytic (``d A⁻¹ = −A⁻¹ dA A⁻¹``, ``d ½log|A| =
    ½ tr(A⁻¹ dA)``), so reverse mode stores only ``A⁻¹``.
    """
    if A.ndim < 2 or A.shape[-1] != A.shape[-2]:
        raise ValueError(f"spd_inverse needs (..., n, n) square matrices, got shape {A.shape}")
    n = A.shape[-1]
    if n > SWEEP_MAX:
        L = jnp.linalg.cholesky(A)
        return chol_inverse(L), jnp.sum(jnp.log(jnp.diagonal(L, axis1=-2, axis2=-1)), axis=-1)
    idx = jnp.arange(n)
    pivots = []
    S = A
    for k in range(n):
        # Sweep on pivot k: S ← S − a aᵀ/d off row/column k; row and column k ← a/d;
        # S_kk ← −1/d. After all n sweeps, S = −A⁻¹. One elementwise expression
        # of S and its column k, which XLA can fuse into one kernel per sweep.
        a = S[..., :, k]
        d = a[..., k]
        pivots.append(d)
        ad = a / d[..., None]
        on_row = (idx == k)[:, None]
        on_col = (idx == k)[None, :]
        S = jnp.where(on_row & on_col, -1.0 / d[..., None, None],
                      jnp.where(on_row, ad[..., None, :],
                                jnp.where(on_col, ad[..., :, None], S - a[..., :, None] * ad[..., None, :])))
    # ½ log|A| = ½ Σ_k log d_k (the pivots are the Cholesky factor's L_kk²), in one kernel.
    half_logdet = jnp.sum(0.5 * jnp.log(jnp.stack(pivots, axis=-1)), axis=-1)
    return symmetrise(-S), half_logdet


@spd_inverse.defjvp
def _spd_inverse_jvp(primals, tangents):
    (A,), (dA,) = primals, tangents
    inv, half_logdet = spd_inverse(A)
    d_inv = -inv @ dA @ inv
    d_half_logdet = 0.5 * jnp.sum(inv * jnp.swapaxes(dA, -1, -2), axis=(-2, -1))
    return (inv, half_logdet), (d_inv, d_half_logdet)


def chol_solve(L: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Solve ``(L Lᵀ) x = b`` with two triangular solves.

    L: (N, N) lower Cholesky factor; b: (N,) or (N, K). (Used instead of
    ``jax.scipy.linalg.cho_solve``, whose reverse-mode derivative w.r.t. the
    factor is ~100× slower on XLA CPU.)
    """
    y = solve_triangular(L, b, lower=True)
    return solve_triangular(L, y, lower=True, trans=1)


def chol_inverse(L: jnp.ndarray) -> jnp.ndarray:
    """``(L Lᵀ)⁻¹`` from the lower Cholesky factor L (..., N, N), symmetric.

    One triangular solve against the identity (``L⁻¹``) and one matrix product
    ``L⁻ᵀ L⁻¹`` (a GEMM), instead of two triangular solves with N right-hand
    sides. Used by the NLML derivative of the GP fit (where it replaced
    autodiff through the factorisation, README "Benchmarks"), by
    ``make_gp_model`` for iK and by :func:`spd_inverse` above ``SWEEP_MAX``.
    """
    n = L.shape[-1]
    eye = jnp.broadcast_to(jnp.eye(n, dtype=L.dtype), L.shape)
    Li = solve_triangular(L, eye, lower=True)
    return symmetrise(jnp.swapaxes(Li, -1, -2) @ Li)
