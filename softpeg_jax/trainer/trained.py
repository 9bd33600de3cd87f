"""A trained policy of the peg-in-hole trainer, and the controller it runs as.

One place for what the trainer, the sweep, the deployment restore and the
robot adapter share about a learned policy: the :class:`TrainedPolicy`
pytree, its shape template (:func:`policy_template`, what a checkpoint or a
saved file is restored into) and the controller a
:class:`~softpeg_jax.trainer.config.TrainConfig` and its parameters make
(:func:`trained_controller`). Needs jax and :mod:`softpeg_jax.policy` only; a
config is read through its ``policy_spec``, ``dims`` and ``spec``.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from softpeg_jax.dims import DimSelection
from softpeg_jax.policy import PolicySpec, init_policy, policy_action

__all__ = ["TrainedPolicy", "policy_controller", "trained_controller", "policy_template"]

Controller = Callable[[jax.Array], tuple[jax.Array, jax.Array]]


class TrainedPolicy(NamedTuple):
    """A learned controller: RBF parameters plus the state normalisation it was trained in.

    The policy sees x̃ = (x - state_shift) / state_scale, with x the variant's
    selected state (D,); shift = the primitive's initial mean, scale = the std
    of the states visited in the random trials. PILCO (GP, rollout, reward,
    policy) runs in these O(1) coordinates so that one optimiser step size
    suits metres, radians and m/s alike.
    """

    params: Any  # RBFPolicyParams over x̃
    state_shift: jax.Array  # (D,)
    state_scale: jax.Array  # (D,)


def policy_controller(
    policy_spec: PolicySpec, dims: DimSelection, default_action: jax.Array, policy: TrainedPolicy
) -> Controller:
    """A controller obs (6,) -> (full action (2,), selected action (F,)) for ``policy``."""

    def controller(obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = (dims.select_state(obs) - policy.state_shift) / policy.state_scale
        u = policy_action(policy_spec, policy.params, x)
        return dims.embed_action(u, default_action), u

    return controller


def trained_controller(config, policy: TrainedPolicy, dtype=None) -> Controller:
    """The controller obs (6,) -> (full action (2,), selected action (F,)) of ``policy``
    trained under the TrainConfig ``config``: its policy spec and dimensions, the
    primitive's default command (in ``dtype``; None: JAX's default float) on the
    action dims it does not learn. Traceable (the policy may be traced)."""
    default = jnp.asarray(config.spec.default_action, dtype)
    return policy_controller(config.policy_spec, config.dims, default, policy)


def policy_template(config, n_sessions: int | None = None):
    """Abstract (shape/dtype) :class:`TrainedPolicy` of the TrainConfig ``config``,
    with a leading axis of ``n_sessions`` (None: one policy, no session axis)."""
    d = len(config.dims.state_idx)
    tpl = jax.eval_shape(
        lambda k: TrainedPolicy(init_policy(k, config.policy_spec, jnp.zeros(d), jnp.eye(d)),
                                jnp.zeros(d), jnp.ones(d)), jax.random.PRNGKey(0))
    if n_sessions is None:
        return tpl
    return jax.tree_util.tree_map(lambda t: jax.ShapeDtypeStruct((n_sessions,) + t.shape, t.dtype), tpl)
