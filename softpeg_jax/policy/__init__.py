"""Policies (RBF / linear) with saturation, deterministic and moment-matched.

``policy_action`` is what runs in the simulator/robot; ``policy_moments`` is
what PILCO propagates. Both apply the spec's saturation. Each kind of policy is
one :class:`~softpeg_jax.policy.kind.PolicyKind`, a tuple of pure functions
(:data:`POLICY_KINDS`); the functions here look the spec's kind up once
(:func:`policy_kind`) and add the checks and the saturation.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Tuple, Union

import jax
import jax.numpy as jnp
import numpy as np

from ..checks import check_count, check_finite, check_gaussian, check_shape, warn_float32
from .kind import PolicyKind
from .linear import LINEAR_POLICY, LinearPolicyParams
from .rbf import RBF_POLICY, RBFPolicyParams, rbf_weights
from .saturation import SATURATIONS, _saturation_moments_core, saturate, saturation_moments, sin_moments

__all__ = [
    "PolicySpec",
    "PolicyParams",
    "PolicyKind",
    "POLICY_KINDS",
    "RBFPolicyParams",
    "LinearPolicyParams",
    "policy_kind",
    "init_policy",
    "policy_action",
    "policy_moments",
    "policy_moments_core",
    "policy_weights_core",
    "saturation_moments",
    "saturate",
    "sin_moments",
    "rbf_weights",
    "validate_policy_params",
]

#: the kinds of policy by the name a :class:`PolicySpec` gives
POLICY_KINDS: dict[str, PolicyKind] = {"rbf": RBF_POLICY, "linear": LINEAR_POLICY}

PolicyParams = Union[RBFPolicyParams, LinearPolicyParams]


@dataclass(frozen=True)
class PolicySpec:
    """Static policy description.

    kind: 'rbf' | 'linear'. state_dim: D. action_dim: F. n_basis: H (RBF
    only). u_max: F positive floats (action units). saturation: 'sin' |
    'sin3' | 'none'. noise_var: σ_π², the fixed pseudo-target noise variance
    of the RBF policy (regulariser of β = (K + σ_π² I)⁻¹ t).
    """

    kind: str = "rbf"
    state_dim: int = 2
    action_dim: int = 1
    n_basis: int = 10
    u_max: Tuple[float, ...] = (1.0,)
    saturation: str = "sin"
    noise_var: float = 0.01

    def __post_init__(self):
        object.__setattr__(self, "u_max", tuple(float(u) for u in np.atleast_1d(self.u_max)))
        if self.kind not in POLICY_KINDS:
            raise ValueError(f"PolicySpec.kind must be one of {tuple(POLICY_KINDS)}, got {self.kind!r}")
        if self.saturation not in SATURATIONS:
            raise ValueError(f"PolicySpec.saturation must be one of {SATURATIONS}, got {self.saturation!r}")
        for name in ("state_dim", "action_dim", "n_basis"):
            check_count(f"PolicySpec.{name}", getattr(self, name))
        if len(self.u_max) != self.action_dim:
            raise ValueError(f"PolicySpec.u_max must have action_dim={self.action_dim} entries, got {len(self.u_max)}")
        if not all(u > 0 and np.isfinite(u) for u in self.u_max):
            raise ValueError("PolicySpec.u_max entries must be finite and > 0")
        if not (self.noise_var > 0 and np.isfinite(self.noise_var)):
            raise ValueError(f"PolicySpec.noise_var must be finite and > 0, got {self.noise_var!r}")


def policy_kind(spec: PolicySpec) -> PolicyKind:
    """The functions of ``spec``'s kind of policy."""
    return POLICY_KINDS[spec.kind]


def validate_policy_params(spec: PolicySpec, params) -> None:
    """Raise ValueError if ``params`` does not match ``spec`` (shapes, finiteness)."""
    kind = policy_kind(spec)
    if not isinstance(params, kind.params):
        raise ValueError(f"{spec.kind} policy needs {kind.params.__name__}, got {type(params).__name__}")
    kind.check(spec, params)
    for name, leaf in params._asdict().items():
        check_finite(f"params.{name}", leaf)


def init_policy(key, spec: PolicySpec, init_mean, init_cov) -> PolicyParams:
    """Initial policy parameters.

    RBF: centres ~ N(init_mean, init_cov) (H, D), pseudo-targets 0.1·N(0,1)
    (H, F), log_lengthscales = log of the per-dimension init std (F, D).
    Linear: W, b ~ 0.1·N(0, 1). init_mean: (D,); init_cov: (D, D) PSD.
    """
    init_mean = jnp.asarray(init_mean)
    if not jnp.issubdtype(init_mean.dtype, jnp.floating):
        init_mean = init_mean.astype(jnp.float32)
    check_gaussian("init_mean", init_mean, "init_cov", init_cov, spec.state_dim)
    init_cov = jnp.asarray(init_cov, init_mean.dtype)
    init = _init_jit if policy_kind(spec).jit_init else _init
    return init(key, spec, init_mean, init_cov)


def _init(key, spec, init_mean, init_cov):
    return policy_kind(spec).init(key, spec, init_mean, init_cov)


_init_jit = jax.jit(_init, static_argnums=(1,))


def _u_max(spec, dtype):
    return jnp.asarray(spec.u_max, dtype)


@partial(jax.jit, static_argnames=("spec",))
def policy_action_core(spec: PolicySpec, params, x):
    u = policy_kind(spec).action(spec, params, x)
    return saturate(spec.saturation, u, _u_max(spec, u.dtype))


def policy_weights_core(spec: PolicySpec, params):
    """What :func:`policy_moments_core` may take precomputed: the RBF policy's
    β (F, H) (:func:`rbf_weights`); None for the linear policy. A rollout
    computes it once, outside its step loop, so that the gradient flows
    through the H×H inverse once rather than at every step."""
    return policy_kind(spec).weights(spec, params)


@partial(jax.jit, static_argnames=("spec",))
def policy_moments_core(spec: PolicySpec, params, m, s, weights=None):
    """Saturated action moments (see :func:`policy_moments`); ``weights``:
    :func:`policy_weights_core` of ``params`` or None (computed here)."""
    mu, su, cu = policy_kind(spec).moments(spec, params, m, s, weights)
    mean, cov, cs = _saturation_moments_core(spec.saturation, mu, su, _u_max(spec, mu.dtype))
    return mean, cov, cu @ cs


def policy_action(spec: PolicySpec, params, x) -> jnp.ndarray:
    """Deterministic saturated action u (F,) at state x (D,) (simulator / robot)."""
    validate_policy_params(spec, params)
    check_shape("x", x, (spec.state_dim,))
    check_finite("x", x)
    return policy_action_core(spec, params, jnp.asarray(x))


def policy_moments(spec: PolicySpec, params, m, s):
    """Moments of the saturated action for x ~ N(m, s), as PILCO approximates them.

    Two stages: the pre-saturation action ũ = π̃(x) is moment-matched to a
    Gaussian N(m̃, ṽ) (exact mean and covariance of the RBF network or the
    linear map), then the saturation's moments are exact for that Gaussian
    (:func:`~softpeg_jax.policy.saturation.saturation_moments`). For an RBF
    policy ũ is not Gaussian, so the result approximates the true moments of
    sat(π̃(x)); the two agree when s is small against the basis widths.

    Args: m (D,), s (D, D) PSD.
    Returns: mean (F,), cov (F, F), io (D, F) = s⁻¹cov[x, u]
      (pre-saturation io chained with the saturation's V⁻¹cov[ũ, u]).
    """
    validate_policy_params(spec, params)
    check_gaussian("m", m, "s", s, spec.state_dim)
    warn_float32("policy_moments", m, s)
    return policy_moments_core(spec, params, jnp.asarray(m), jnp.asarray(s))
