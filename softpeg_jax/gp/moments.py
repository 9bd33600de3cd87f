"""Exact moment matching of (sums of) GPs with SE kernels under Gaussian inputs.

One implementation serves both the dynamics GP and the RBF policy
(Deisenroth & Rasmussen 2011 §2.2; GUIDE §2). For a test input
x̃ ~ N(μ, Σ), ν_i = x̃_i − μ and per output a:

* mean ``μ_a = β_aᵀ q_a``, ``q_ai = s_a² |ΣΛ_a⁻¹ + I|^(-½) exp(-½ ν_iᵀ(Σ+Λ_a)⁻¹ν_i)``;
* ``Σ⁻¹cov[x̃, f_a] = Σ_i β_ai q_ai (Σ+Λ_a)⁻¹ ν_i``;
* ``E[f_a f_b] = β_aᵀ Q β_b + δ_ab (s_a² − tr(iK_a Q))`` (the bracket only for
  a *probabilistic* GP, ``iK`` given; a deterministic function — the RBF
  policy — passes ``iK=None``).

Everything is evaluated in symmetric forms whose matrices are ≥ I
(inverted by :func:`~softpeg_jax.gp.kernels.spd_inverse`):
``|ΣΛ⁻¹+I| = |Λ^-½ Σ Λ^-½ + I|`` and, with ``D_ab = Λ_a⁻¹+Λ_b⁻¹``,
``R⁻¹Σ = D^-½ (I − B_ab⁻¹) D^-½`` with ``B_ab = D^½ Σ D^½ + I`` (never inverts Σ,
so singular input covariances are fine).
"""

from __future__ import annotations

from typing import Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from .kernels import spd_inverse, symmetrise
from .pair_sums import live_rows, masked_offset, pair_sums, tile_padding
from .regression import GPModel, make_gp_model, validate_gp_data, validate_gp_model
from ..checks import check_gaussian, warn_float32

__all__ = ["moment_match", "gp_moments", "predict_moments", "pad_for_pair_sums"]

# Absolute jitter on the (≥ I) matrices B and B_ab.
_B_JITTER = 1e-12


def _inverse_psd_plus_identity(B):
    """(B⁻¹, ½ log|B|) of a matrix B ≥ I (plus a tiny absolute jitter)."""
    eye = jnp.eye(B.shape[-1], dtype=B.dtype)
    return spd_inverse(symmetrise(B) + _B_JITTER * eye)


def _input_inverses(lengthscales, s, iu, ju):
    """Every D x D inverse of one moment-matching call, in one batched spd_inverse.

    Per output a, ``B_a = Λ_a^-½ Σ Λ_a^-½ + I`` (first moments); per pair
    (a, b) (diagonal pairs first, then a < b), ``B_ab = D_ab^½ Σ D_ab^½ + I``
    with ``D_ab = Λ_a⁻¹ + Λ_b⁻¹``. One call instead of three: spd_inverse is a
    chain of n small kernels (its sweeps), and on a GPU at these sizes the
    number of kernels, not their size, is what costs (docs/benchmarks.md).

    Args: lengthscales (E, D); s (D, D); iu, ju the output pairs a < b.
    Returns: Λ^-½ (E, D), Λ⁻¹ (E, D), D_ab^½ (P, D) with P = E(E+1)/2,
    B⁻¹ (E + P, D, D), ½ log|B| (E + P,).
    """
    eye = jnp.eye(s.shape[-1], dtype=s.dtype)
    il = 1.0 / lengthscales  # (E, D) Λ^-½
    iell2 = lengthscales ** -2  # (E, D) Λ⁻¹
    dh = jnp.concatenate([jnp.sqrt(2.0 * iell2), jnp.sqrt(iell2[iu] + iell2[ju])])  # (P, D) D_ab^½
    scales = jnp.concatenate([il, dh])  # (E + P, D)
    B_inv, half_logdet = _inverse_psd_plus_identity(scales[:, :, None] * s[None] * scales[:, None, :] + eye)
    return il, iell2, dh, B_inv, half_logdet


def _first_moments(nu, fmask, il, signal_var, beta, B_inv, half_logdet):
    """Means (E,) and ``Σ⁻¹cov[x̃, f]`` rows (E, D) from ν (N, D), Λ^-½ (E, D) and the B_a⁻¹ (E, D, D)."""

    def first(il_a, sf2, b, Bi, hl):
        inn = nu * il_a  # Λ^-½ ν
        t = inn @ Bi  # B⁻¹ Λ^-½ ν (B symmetric)
        q = sf2 * jnp.exp(-0.5 * jnp.sum(inn * t, axis=1) - hl) * fmask
        bq = b * q
        return jnp.sum(bq), (t * il_a).T @ bq  # (Σ+Λ)⁻¹ν = Λ^-½ B⁻¹ Λ^-½ ν

    return jax.vmap(first)(il, signal_var, beta, B_inv, half_logdet)


def _pair_factors(nu, mask, ia, ib, dh_ab, Bi, hl, lk_a, lk_b):
    """(c, d, U, V) with Q_ij = exp(c_i + d_j + U_i·V_j)
    = k_a(x_i, μ) k_b(x_j, μ) |R|^-½ exp(½ z_ijᵀ R⁻¹Σ z_ij) (masked rows: 0)."""
    u = nu * (ia / dh_ab)
    v = nu * (ib / dh_ab)
    Pu = u - u @ Bi  # (I − B⁻¹) u
    Pv = v - v @ Bi
    c = lk_a + 0.5 * jnp.sum(u * Pu, axis=1) - hl
    d = lk_b + 0.5 * jnp.sum(v * Pv, axis=1)
    off = masked_offset(c.dtype)
    return jnp.where(mask, c, off), jnp.where(mask, d, off), u, Pv


def _second_moments(nu, mask, lengthscales, signal_var, beta, iK, iell2, dh, B_inv, half_logdet, iu, ju):
    """``E[f_a f_b]`` (E, E) over the upper triangle of output pairs.

    Diagonal pairs a = b carry the posterior-variance term
    ``s_a² − tr(iK_a Q_aa)`` (``iK`` given); the off-diagonal ones need only
    ``β_aᵀ Q_ab β_b``, so iK (E, N, N) is read E times, not E(E+1)/2 (and never
    gathered per pair). Q itself is never stored for the backward pass (see
    pair_sums). A buffer filled from the front has its masked rows last: the
    fused kernel then visits only the tiles of rows below n_live (the dense
    path ignores it).
    """
    E = beta.shape[0]
    dtype = nu.dtype
    log_k = jnp.log(signal_var)[:, None] - 0.5 * jnp.sum(
        (nu[None, :, :] / lengthscales[:, None, :]) ** 2, axis=-1
    )  # (E, N): log k_a(x̃_i, μ)
    with_var = iK is not None
    n_live = live_rows(mask)

    def same_pair(ia, dh_ab, Bi, hl, lk, b, iKa):
        return pair_sums(*_pair_factors(nu, mask, ia, ia, dh_ab, Bi, hl, lk, lk), b, b,
                         iKa if with_var else None, n_live=n_live)

    def cross_pair(ia, ib, dh_ab, Bi, hl, lk_a, lk_b, b_a, b_b):
        return pair_sums(*_pair_factors(nu, mask, ia, ib, dh_ab, Bi, hl, lk_a, lk_b), b_a, b_b, n_live=n_live)[0]

    iK_arg = iK.astype(dtype) if with_var else jnp.zeros((), dtype)
    diag_vals, trs = jax.vmap(same_pair, in_axes=(0, 0, 0, 0, 0, 0, 0 if with_var else None))(
        iell2, dh[:E], B_inv[E:2 * E], half_logdet[E:2 * E], log_k, beta, iK_arg)
    diag_term = diag_vals + (signal_var - trs if with_var else 0.0)
    M2 = jnp.diag(diag_term)
    if E > 1:
        off = jax.vmap(cross_pair)(iell2[iu], iell2[ju], dh[E:], B_inv[2 * E:], half_logdet[2 * E:],
                                   log_k[iu], log_k[ju], beta[iu], beta[ju])
        M2 = M2.at[iu, ju].set(off).at[ju, iu].set(off)
    return M2


@jax.jit
def moment_match(
    X: jnp.ndarray,
    mask: jnp.ndarray,
    beta: jnp.ndarray,
    lengthscales: jnp.ndarray,
    signal_var: jnp.ndarray,
    m: jnp.ndarray,
    s: jnp.ndarray,
    iK: Optional[jnp.ndarray] = None,
) -> Tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Moments of ``f(x̃) = [β_aᵀ k_a(X, x̃)]_a`` for x̃ ~ N(m, s).

    Args:
      X: (N, D) training / basis inputs. mask: (N,) bool (False rows give
        exactly zero q and Q entries; their X may be garbage).
      beta: (E, N) weights (zero on masked rows). lengthscales: (E, D) ℓ_a.
      signal_var: (E,) s_a². m: (D,) input mean. s: (D, D) input covariance.
      iK: (E, N, N) ``(K_a+σ_a²I)⁻¹`` for a probabilistic GP (adds the
        posterior-variance term ``δ_ab (s_a² − tr(iK_a Q))``) or ``None`` for a
        deterministic function.
    Returns:
      mean (E,), cov (E, E) (symmetrised, no noise), io (D, E) = s⁻¹cov[x̃, f].
    """
    dtype = jnp.result_type(X, beta, m, s)
    X = X.astype(dtype)
    m = m.astype(dtype)
    s = symmetrise(s.astype(dtype))
    beta = beta.astype(dtype)
    lengthscales = lengthscales.astype(dtype)
    signal_var = signal_var.astype(dtype)
    E = beta.shape[0]
    nu = jnp.where(mask[:, None], X, m[None, :]) - m[None, :]  # (N, D)
    iu, ju = np.triu_indices(E, k=1)  # off-diagonal output pairs a < b

    il, iell2, dh, B_inv, half_logdet = _input_inverses(lengthscales, s, iu, ju)
    mean, io = _first_moments(nu, mask.astype(dtype), il, signal_var, beta, B_inv[:E], half_logdet[:E])
    M2 = _second_moments(nu, mask, lengthscales, signal_var, beta, iK, iell2, dh, B_inv, half_logdet, iu, ju)
    cov = symmetrise(M2 - jnp.outer(mean, mean))
    return mean, cov, io.T


def pad_for_pair_sums(model: GPModel) -> GPModel:
    """``model`` with masked rows appended up to a multiple of the fused pair
    kernel's tile (:data:`~softpeg_jax.gp.pair_sums.BLOCK`) when
    :func:`gp_moments` will use that kernel; otherwise ``model`` itself.

    Moments are unchanged (masked rows contribute exactly 0). The kernel pads
    whatever is not aligned, iK (E, N, N) included, at every call; padding the
    model once, outside the rollout's and the optimiser's loops, removes that
    copy from every step (XLA does not hoist it). Shapes: N -> N rounded up.
    """
    pad = tile_padding(model.X.shape[0])
    if pad == 0:
        return model
    rows = lambda a, axes: jnp.pad(a, [(0, pad) if i in axes else (0, 0) for i in range(a.ndim)])  # noqa: E731
    return model._replace(X=rows(model.X, (0,)), mask=rows(model.mask, (0,)), beta=rows(model.beta, (1,)),
                          iK=rows(model.iK, (1, 2)))


def gp_moments(model: GPModel, m: jnp.ndarray, s: jnp.ndarray):
    """Exact moments of the GP prediction at x̃ ~ N(m, s).

    Args:
      model: a :class:`GPModel` (raw units). m: (D,). s: (D, D).
    Returns:
      mean (E,) (includes ``model.y_mean``), cov (E, E) (latent f: no noise
      added), io (D, E) = s⁻¹cov[x̃, f].
    For an all-masked model this is the prior: mean = y_mean,
    cov = diag(signal_var), io = 0.
    Raises:
      ValueError: shapes that do not match; for concrete inputs also
        non-positive hyperparameters, a non-finite m or a non-PSD s. Under
        ``jit``/``vmap`` only the shapes are checked (once, when tracing).
    Precision: the dtype of the inputs (float32 without ``jax_enable_x64``,
    with a one-time warning; enable float64 for moment matching).
    """
    validate_gp_model(model)
    check_gaussian("m", m, "s", s, np.shape(model.X)[1])
    warn_float32("gp_moments", model.X, m, s)
    return _gp_moments(model, jnp.asarray(m), jnp.asarray(s))


@jax.jit
def _gp_moments(model: GPModel, m: jnp.ndarray, s: jnp.ndarray):
    mean, cov, io = moment_match(
        model.X, model.mask, model.beta, model.lengthscales, model.signal_var, m, s, iK=model.iK
    )
    return mean + model.y_mean.astype(mean.dtype), cov, io


_MISSING = object()


def predict_moments(X, Y, mask, lengthscales=_MISSING, signal_var=_MISSING, noise_var=_MISSING, m=_MISSING,
                    s=_MISSING):
    """Reference entry point: validate, factorise (prior mean 0) and moment-match.

    ``predict_moments(X, Y, mask, lengthscales, signal_var, noise_var, m, s)``:
    all eight are required; the third is the mask (``jnp.ones(N, bool)`` for
    a buffer without padding).

    Args:
      X: (N, D) inputs (for a dynamics model [x, u]). Y: (N, E) targets.
      mask: (N,) bool, the valid rows.
      lengthscales: (E, D) > 0. signal_var: (E,) > 0. noise_var: (E,) > 0.
      m: (D,) input mean. s: (D, D) PSD input covariance.
    Returns:
      mean (E,), cov (E, E), io (D, E) as :func:`gp_moments`.
    Raises:
      ValueError on mismatched shapes, non-positive hyperparameters, non-finite
      inputs or a non-PSD ``s`` (value checks only for concrete inputs).
      TypeError: an argument missing (the message names them, in order).
    """
    args = dict(X=X, Y=Y, mask=mask, lengthscales=lengthscales, signal_var=signal_var, noise_var=noise_var, m=m, s=s)
    missing = [k for k, v in args.items() if v is _MISSING]
    if missing:
        given = sum(v is not _MISSING for v in args.values())
        raise TypeError(
            f"predict_moments(X, Y, mask, lengthscales, signal_var, noise_var, m, s) takes 8 arguments, got {given} "
            f"(missing {', '.join(missing)}); the third is the (N,) bool mask of valid rows: pass "
            "jnp.ones(N, bool) when every row is valid")
    validate_gp_data(X, Y, mask, lengthscales, signal_var, noise_var)
    check_gaussian("m", m, "s", s, np.shape(X)[1])
    warn_float32("predict_moments", X, m, s)
    model = make_gp_model(X, Y, mask, lengthscales, signal_var, noise_var)
    return _gp_moments(model, jnp.asarray(m), jnp.asarray(s))
