"""RBF (deterministic GP) policy: ``ũ_f(x) = Σ_i β_fi k_f(c_i, x)``.

``β_f = (K_f + σ_π² I)⁻¹ t_f`` with pseudo-inputs (centres) c (H, D),
pseudo-targets t (H, F), per-output ARD lengthscales and signal variance 1.
Its moments under a Gaussian state are the shared GP moment-matching code
without the posterior-variance term (:func:`softpeg_jax.gp.moment_match`,
``iK=None``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..checks import check_shape
from ..gp.kernels import masked_gram, se_kernel, spd_inverse
from ..gp.moments import moment_match
from .kind import PolicyKind

__all__ = ["RBFPolicyParams", "rbf_weights", "rbf_action", "rbf_moments", "init_rbf", "RBF_POLICY"]


class RBFPolicyParams(NamedTuple):
    """centres (H, D) state units; targets (H, F) pre-saturation units;
    log_lengthscales (F, D) log state units."""

    centres: jnp.ndarray
    targets: jnp.ndarray
    log_lengthscales: jnp.ndarray


def rbf_weights(params: RBFPolicyParams, noise_var) -> jnp.ndarray:
    """β (F, H) = (K_f + σ_π² I)⁻¹ t_f (jittered, signal variance 1; H <= 16
    is inverted by sweeps, no factorisation call). A rollout computes it once
    (``policy.policy_weights_core``), not at every step."""
    H = params.centres.shape[0]
    dtype = params.centres.dtype
    mask = jnp.ones((H,), bool)
    one = jnp.ones((), dtype)

    def one_out(log_ell, t):
        K = masked_gram(params.centres, mask, jnp.exp(log_ell), one, jnp.asarray(noise_var, dtype))
        return spd_inverse(K)[0] @ t

    return jax.vmap(one_out, in_axes=(0, 1))(params.log_lengthscales, params.targets)


def rbf_action(params: RBFPolicyParams, noise_var, x: jnp.ndarray) -> jnp.ndarray:
    """Pre-saturation action ũ (F,) at state x (D,)."""
    beta = rbf_weights(params, noise_var)

    def one_out(log_ell, b):
        return b @ se_kernel(params.centres, x[None, :], jnp.exp(log_ell), 1.0)[:, 0]

    return jax.vmap(one_out)(params.log_lengthscales, beta)


def rbf_moments(params: RBFPolicyParams, noise_var, m, s, beta=None):
    """Pre-saturation moments: mean (F,), cov (F, F), io (D, F) = s⁻¹cov[x, ũ].

    ``beta``: :func:`rbf_weights` of ``params``, if the caller computed them
    already (a rollout does so once, not at every step); None: computed here."""
    if beta is None:
        beta = rbf_weights(params, noise_var)
    H = params.centres.shape[0]
    F = params.targets.shape[1]
    dtype = params.centres.dtype
    return moment_match(
        params.centres,
        jnp.ones((H,), bool),
        beta,
        jnp.exp(params.log_lengthscales),
        jnp.ones((F,), dtype),
        m,
        s,
        iK=None,
    )


def init_rbf(key, n_basis, action_dim, init_mean, init_cov) -> RBFPolicyParams:
    """Centres ~ N(init_mean, init_cov), targets ~ 0.1·N(0, 1),
    lengthscales = per-dimension std of init_cov (1 where that std is 0)."""
    D = init_mean.shape[0]
    dtype = init_mean.dtype
    k1, k2 = jax.random.split(key)
    eye = jnp.eye(D, dtype=dtype)
    scale = jnp.maximum(jnp.max(jnp.abs(jnp.diagonal(init_cov))), 1.0)
    L = jnp.linalg.cholesky(0.5 * (init_cov + init_cov.T) + 1e-10 * scale * eye)
    centres = init_mean + jax.random.normal(k1, (n_basis, D), dtype) @ L.T
    targets = 0.1 * jax.random.normal(k2, (n_basis, action_dim), dtype)
    std = jnp.sqrt(jnp.diagonal(init_cov))
    std = jnp.where(std > 0, std, 1.0)
    log_ell = jnp.broadcast_to(jnp.log(std), (action_dim, D))
    return RBFPolicyParams(centres, targets, log_ell)


def _check(spec, params) -> None:
    H, D, F = spec.n_basis, spec.state_dim, spec.action_dim
    check_shape("params.centres", params.centres, (H, D))
    check_shape("params.targets", params.targets, (H, F))
    check_shape("params.log_lengthscales", params.log_lengthscales, (F, D))


#: the RBF policy's functions (see :class:`~softpeg_jax.policy.kind.PolicyKind`)
RBF_POLICY = PolicyKind(
    params=RBFPolicyParams,
    init=lambda key, spec, init_mean, init_cov: init_rbf(key, spec.n_basis, spec.action_dim, init_mean, init_cov),
    jit_init=True,
    check=_check,
    action=lambda spec, params, x: rbf_action(params, spec.noise_var, x),
    weights=lambda spec, params: rbf_weights(params, spec.noise_var),
    moments=lambda spec, params, m, s, weights: rbf_moments(params, spec.noise_var, m, s, weights),
)
