"""Linear policy ``ũ = W x + b`` and its exact Gaussian moments."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..checks import check_shape
from ..gp.kernels import symmetrise
from .kind import PolicyKind

__all__ = ["LinearPolicyParams", "linear_action", "linear_moments", "init_linear", "LINEAR_POLICY"]


class LinearPolicyParams(NamedTuple):
    """weight (F, D) pre-saturation units per state unit; bias (F,)."""

    weight: jnp.ndarray
    bias: jnp.ndarray


def linear_action(params: LinearPolicyParams, x):
    """Pre-saturation action (F,) at state x (D,)."""
    return params.weight @ x + params.bias


def linear_moments(params: LinearPolicyParams, m, s):
    """mean W m + b (F,), cov W s Wᵀ (F, F), io = Wᵀ (D, F) = s⁻¹cov[x, ũ]."""
    W = params.weight
    return W @ m + params.bias, symmetrise(W @ s @ W.T), W.T


def init_linear(key, action_dim, init_mean, init_cov, scale=0.1) -> LinearPolicyParams:
    """W ~ scale·N(0, 1) (F, D), b ~ scale·N(0, 1) (F,)."""
    D = init_mean.shape[0]
    k1, k2 = jax.random.split(key)
    W = scale * jax.random.normal(k1, (action_dim, D), init_mean.dtype)
    b = scale * jax.random.normal(k2, (action_dim,), init_mean.dtype)
    return LinearPolicyParams(W, b)


def _check(spec, params) -> None:
    check_shape("params.weight", params.weight, (spec.action_dim, spec.state_dim))
    check_shape("params.bias", params.bias, (spec.action_dim,))


#: the linear policy's functions (see :class:`~softpeg_jax.policy.kind.PolicyKind`)
LINEAR_POLICY = PolicyKind(
    params=LinearPolicyParams,
    init=lambda key, spec, init_mean, init_cov: init_linear(key, spec.action_dim, init_mean, init_cov),
    jit_init=False,
    check=_check,
    action=lambda spec, params, x: linear_action(params, x),
    weights=lambda spec, params: None,
    moments=lambda spec, params, m, s, weights: linear_moments(params, m, s),
)
