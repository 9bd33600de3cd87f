"""A kind of policy as a tuple of pure functions (optax's ``GradientTransformation`` idiom).

Each kind (:data:`softpeg_jax.policy.rbf.RBF_POLICY`,
:data:`softpeg_jax.policy.linear.LINEAR_POLICY`) is one :class:`PolicyKind`;
:mod:`softpeg_jax.policy` looks the spec's kind up once and calls its
functions, so no branch on the kind is spread over the module. Every function
takes the static :class:`~softpeg_jax.policy.PolicySpec` first and works on
the pre-saturation action ũ; the saturation is applied by the caller.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

__all__ = ["PolicyKind"]


class PolicyKind(NamedTuple):
    """The functions of one kind of policy.

    params: the kind's parameter NamedTuple.
    init: ``(key, spec, init_mean (D,), init_cov (D, D)) -> params``, traceable
      (the policy optimiser ``vmap`` s it over restart keys).
    jit_init: whether :func:`~softpeg_jax.policy.init_policy` compiles ``init``
      (once per shape: the RBF's Cholesky) rather than running it op by op.
    check: ``(spec, params) -> None``; ValueError if a leaf has the wrong shape.
    action: ``(spec, params, x (D,)) -> ũ (F,)``.
    weights: ``(spec, params) -> weights or None``, what ``moments`` may take
      precomputed (computed once per rollout, outside its step loop).
    moments: ``(spec, params, m (D,), s (D, D), weights or None) -> (mean (F,),
      cov (F, F), io (D, F) = s⁻¹cov[x, ũ])`` of ũ for x ~ N(m, s).
    """

    params: type
    init: Callable[..., Any]
    jit_init: bool
    check: Callable[..., None]
    action: Callable[..., Any]
    weights: Callable[..., Any]
    moments: Callable[..., Any]
