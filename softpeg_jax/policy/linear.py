"""Linear policy ``ũ = W x + b`` and its exact Gaussian moments."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..gp.kernels import symmetrise

__all__ = ["LinearPolicyParams", "linear_action", "linear_moments", "init_linear"]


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
