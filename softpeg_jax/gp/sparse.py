"""Sparse GP regression with inducing inputs (VFE or FITC) as a :class:`GPModel`.

With M inducing inputs Z (M, D), one output, kernel k and noise σ²:

* Q_XX = K_XZ K_ZZ⁻¹ K_ZX; per-row noise Λ = σ² I (VFE / DTC, Titsias 2009) or
  Λ = diag(K_XX − Q_XX) + σ² I (FITC, Snelson & Ghahramani 2006);
* Σ = (K_ZZ + K_ZX Λ⁻¹ K_XZ)⁻¹; the predictive at x is
  mean ``k_xZ β`` with ``β = Σ K_ZX Λ⁻¹ y`` (M,) and latent variance
  ``k_xx − k_xZ (K_ZZ⁻¹ − Σ) k_Zx``.

That is the exact GP's predictive with the training inputs replaced by Z,
β by the sparse β and (K + σ²I)⁻¹ by ``K_ZZ⁻¹ − Σ``. So
:func:`sparse_gp_model` returns a :class:`~softpeg_jax.gp.regression.GPModel`
with ``X = Z`` and those β and iK, and the one implementation of moment
matching (:func:`~softpeg_jax.gp.moments.moment_match`, which computes
``E[f_a f_b] = β_aᵀ Q β_b + δ_ab (s_a² − tr(iK_a Q))``) serves both; the
rollout and the policy optimisation see M rows instead of N. With Z = X (and
no inducing jitter) both VFE and FITC reduce to the exact GP: Σ = (K + K σ⁻² K)⁻¹
gives β = (K + σ²I)⁻¹y and K⁻¹ − Σ = (K + σ²I)⁻¹ (FITC: diag(K − Q) = 0).

Numerics: L = chol(K_ZZ + δ s² I), A = L⁻¹ K_ZX Λ^-½ (M, N), B = I + A Aᵀ,
L_B = chol(B); β = L⁻ᵀ L_B⁻ᵀ L_B⁻¹ A Λ^-½ y and K_ZZ⁻¹ − Σ = L⁻ᵀ (I − B⁻¹) L⁻¹:
O(N M²) per output, no N × N matrix. The noise carries the exact GP's Gram
jitter (σ² + ``default_jitter``·s², :func:`~softpeg_jax.gp.kernels.masked_gram`)
so that Z = X reproduces :func:`~softpeg_jax.gp.regression.make_gp_model`
up to the inducing jitter δ (relative difference about δ s²/σ²).

Masks: rows of X with ``mask`` False and inducing rows with ``z_mask`` False
contribute nothing (a buffer not yet full; fewer valid rows than inducing
points). Hyperparameters are fitted by :func:`~softpeg_jax.gp.fit.fit_gp` with
``GPFitConfig(sparse=SparseGPConfig(...))``, on the negative VFE bound or the
FITC negative log marginal likelihood (:func:`sparse_nlml`).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import solve_triangular

from .kernels import default_jitter, masked_gram, se_kernel, symmetrise
from .regression import GPModel
from ..checks import check_count, check_real

__all__ = ["SparseGPConfig", "sparse_gp_model", "sparse_nlml", "select_inducing"]

METHODS = ("vfe", "fitc")


@dataclass(frozen=True)
class SparseGPConfig:
    """Static configuration of a sparse GP.

    method: 'vfe' (variational free energy / DTC predictive) or 'fitc'.
    n_inducing: M >= 1 inducing inputs, a random subset of the valid training
      rows, drawn at each fit (all valid rows, padded with masked ones, when
      there are at most M).
    jitter: relative jitter δ on K_ZZ (times s²).
    """

    method: str = "vfe"
    n_inducing: int = 100
    jitter: float = 1e-8

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"SparseGPConfig.method must be one of {METHODS}, got {self.method!r}")
        object.__setattr__(self, "n_inducing", check_count("SparseGPConfig.n_inducing", self.n_inducing, 1))
        object.__setattr__(self, "jitter", check_real("SparseGPConfig.jitter", self.jitter, low=0))


def select_inducing(key, X, mask, n_inducing: int):
    """A random subset of ``n_inducing`` valid rows of X (jittable).

    Args: key; X (N, D); mask (N,) bool; n_inducing: M (static int, >= 1).
    Returns: Z (M, D), z_mask (M,) bool. Valid rows come first (in random
    order); when fewer than M rows are valid, the rest are masked. M > N pads
    with masked zero rows.
    """
    if int(n_inducing) < 1:
        raise ValueError(f"n_inducing must be >= 1, got {n_inducing}")
    N = X.shape[0]
    if n_inducing > N:
        pad = n_inducing - N
        X = jnp.concatenate([X, jnp.zeros((pad, X.shape[1]), X.dtype)])
        mask = jnp.concatenate([mask, jnp.zeros((pad,), bool)])
        N = n_inducing
    u = jax.random.uniform(key, (N,))
    order = jnp.argsort(jnp.where(mask, u, 2.0 + jnp.arange(N) / N))  # valid rows first, random order
    idx = order[:n_inducing]
    z_mask = mask[idx]
    return jnp.where(z_mask[:, None], X[idx], 0.0), z_mask


def _sparse_factor(X, y, mask, Z, z_mask, ell, sf2, sn2, method: str, jitter: float):
    """Factorisation of one output. Returns (nll (), beta (M,), iK (M, M))."""
    dtype = X.dtype
    fm = mask.astype(dtype)
    n = jnp.sum(fm)
    Kzz = masked_gram(Z, z_mask, ell, sf2, jnp.zeros((), dtype), jitter)
    L = jnp.linalg.cholesky(Kzz)
    Kzx = se_kernel(Z, jnp.where(mask[:, None], X, 0.0), ell, sf2)
    Kzx = jnp.where(z_mask[:, None] & mask[None, :], Kzx, 0.0)  # (M, N)
    V = solve_triangular(L, Kzx, lower=True)  # L⁻¹ K_ZX
    q = jnp.sum(V * V, axis=0)  # diag Q_XX
    noise = sn2 + default_jitter(dtype) * sf2  # the exact GP's diagonal
    if method == "fitc":
        lam = noise + jnp.maximum(sf2 - q, 0.0)
    else:
        lam = jnp.broadcast_to(noise, q.shape)
    lam = jnp.where(mask, lam, 1.0)
    r = jnp.where(mask, y, 0.0) / jnp.sqrt(lam)  # Λ^-½ y
    A = V / jnp.sqrt(lam)[None, :]  # (M, N), masked columns 0
    M = Z.shape[0]
    eye = jnp.eye(M, dtype=dtype)
    B = symmetrise(eye + A @ A.T)
    LB = jnp.linalg.cholesky(B)
    c = solve_triangular(LB, A @ r, lower=True)
    beta = solve_triangular(L, solve_triangular(LB, c, lower=True, trans=1), lower=True, trans=1)
    beta = jnp.where(z_mask, beta, 0.0)
    Li = solve_triangular(L, eye, lower=True)  # L⁻¹
    LBi = solve_triangular(LB, eye, lower=True)  # L_B⁻¹
    Binv = LBi.T @ LBi
    iK = symmetrise(Li.T @ (eye - Binv) @ Li)
    iK = jnp.where(z_mask[:, None] & z_mask[None, :], iK, 0.0)
    # −log N(y | 0, Q + Λ) (+ the VFE trace term)
    logdet = jnp.sum(jnp.where(mask, jnp.log(lam), 0.0)) + 2.0 * jnp.sum(jnp.log(jnp.diagonal(LB)))
    quad = r @ r - c @ c
    nll = 0.5 * (quad + logdet + n * jnp.log(2.0 * jnp.pi))
    if method == "vfe":
        nll = nll + 0.5 * jnp.sum(fm * (sf2 - q)) / noise
    return nll, beta, iK


def sparse_nlml(X, y, mask, Z, z_mask, lengthscales, signal_var, noise_var, method: str = "vfe",
                jitter: float = 1e-8):
    """The objective the sparse fit minimises, one output (jittable, differentiable).

    VFE: −(Titsias' lower bound) = −log N(y | 0, Q + σ²I) + tr(K − Q)/(2σ²);
    FITC: −log N(y | 0, Q + Λ). Both ≥ the exact GP's NLML (VFE) or an
    approximation of it (FITC); at Z = X they equal it (δ → 0).
    Args: X (N, D), y (N,), mask (N,) bool, Z (M, D), z_mask (M,) bool,
      lengthscales (D,), signal_var (), noise_var (); method 'vfe' | 'fitc';
      jitter δ (relative, on K_ZZ). Returns: () in y's units (nats).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    return _sparse_factor(X, y, mask, Z, z_mask, lengthscales, signal_var, noise_var, method, jitter)[0]


def sparse_gp_model(X, Y, mask, Z, z_mask, lengthscales, signal_var, noise_var, y_mean=None,
                    method: str = "vfe", jitter: float = 1e-8) -> GPModel:
    """E independent sparse GPs as a :class:`GPModel` over the inducing inputs (pure, jittable).

    Args:
      X: (N, D) training inputs. Y: (N, E) targets. mask: (N,) bool.
      Z: (M, D) inducing inputs. z_mask: (M,) bool (False rows: unused).
      lengthscales: (E, D). signal_var, noise_var: (E,). y_mean: (E,) prior
      mean, default 0. method: 'vfe' | 'fitc'. jitter: δ on K_ZZ (relative).
    Returns:
      GPModel with X = Z (masked rows 0), mask = z_mask, beta (E, M), iK
      (E, M, M) = K_ZZ⁻¹ − Σ: :func:`~softpeg_jax.gp.moments.gp_moments` and
      the PILCO rollout use it as they use an exact model.
    Raises: ValueError for an unknown method or shapes that do not match.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if np.ndim(X) != 2 or np.ndim(Y) != 2 or np.shape(Y)[0] != np.shape(X)[0]:
        raise ValueError(f"X must be (N, D) and Y (N, E), got {np.shape(X)} and {np.shape(Y)}")
    if np.ndim(Z) != 2 or np.shape(Z)[1] != np.shape(X)[1] or np.shape(Z)[0] < 1:
        raise ValueError(f"Z must be (M >= 1, D={np.shape(X)[1]}), got {np.shape(Z)}")
    if np.shape(z_mask) != (np.shape(Z)[0],) or np.shape(mask) != (np.shape(X)[0],):
        raise ValueError(f"mask must be (N,) and z_mask (M,), got {np.shape(mask)} and {np.shape(z_mask)}")
    dtype = jnp.result_type(X, Y, lengthscales, signal_var, noise_var)
    X, Y, Z = (jnp.asarray(a, dtype) for a in (X, Y, Z))
    mask, z_mask = jnp.asarray(mask, bool), jnp.asarray(z_mask, bool)
    E = Y.shape[1]
    y_mean = jnp.zeros((E,), dtype) if y_mean is None else jnp.asarray(y_mean, dtype)
    ell, sf2, sn2 = (jnp.asarray(a, dtype) for a in (lengthscales, signal_var, noise_var))
    Zs = jnp.where(z_mask[:, None], Z, 0.0)

    def one(y, ym, l_, s_, n_):
        _, beta, iK = _sparse_factor(X, y - ym, mask, Zs, z_mask, l_, s_, n_, method, jitter)
        return beta, iK

    beta, iK = jax.vmap(one, in_axes=(1, 0, 0, 0, 0))(Y, y_mean, ell, sf2, sn2)
    return GPModel(Zs, z_mask, beta, iK, ell, sf2, sn2, y_mean)
