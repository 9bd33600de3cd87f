"""Gradient-based policy search on the moment-matched expected return.

``optimise_policy`` runs ``n_restarts`` optimisations in parallel (vmap) for a
fixed budget of ``n_steps`` (lax.scan), each tracking its best-seen
parameters *by value*; the restart with the highest best-seen J is returned.
Non-finite losses/gradients never produce an update and a restart whose J
is non-finite throughout is never chosen (its return is reported as -inf).

Restarts: the RBF policy's random restarts draw centres ~ N(c, C) and set
every lengthscale to ℓ, pseudo-targets ~ σ_t·N(0, 1). By default c, C are the
start distribution of the policy's inputs (m0, S0, or the moments of
z[policy_idx] under ``inputs``), ℓ = sqrt(diag C) (1 where 0) and σ_t = 0.1;
a :class:`RestartDistribution` replaces any of them (e.g. a narrow start
whose std would give lengthscales near 1e-3).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ..gp.moments import pad_for_pair_sums
from ..gp.fit import run_optimiser
from ..gp.regression import GPModel
from ..checks import (
    check_count, check_finite, check_flag, check_gaussian, check_positive, check_real, check_shape, warn_float32,
)
from ..gp.trig import TrigInputs, trig_moments_core
from ..policy import PolicySpec, policy_kind, validate_policy_params
from .rollout import expected_return_core, rollout_dtype, validate_rollout_inputs

__all__ = ["PolicyOptConfig", "PolicyOptInfo", "RestartDistribution", "optimise_policy", "select_best",
           "restart_inits"]


@dataclass(frozen=True)
class PolicyOptConfig:
    """n_steps: fixed iteration budget per restart; learning_rate: Adam step;
    n_restarts: parallel restarts (restart 0 warm-starts from ``init_params``
    when given); optimiser: 'adam' | 'lbfgs'; horizon: T of the rollout; remat: rematerialise
    the rollout's per-step propagation in the gradient (less memory, more compute;
    same results)."""

    n_steps: int = 100
    learning_rate: float = 0.02
    n_restarts: int = 4
    optimiser: str = "adam"
    horizon: int = 15
    remat: bool = False

    def __post_init__(self):
        for name, low in (("n_steps", 0), ("n_restarts", 1), ("horizon", 1)):
            object.__setattr__(self, name, check_count(f"PolicyOptConfig.{name}", getattr(self, name), low))
        if self.optimiser not in ("adam", "lbfgs"):
            raise ValueError(f"PolicyOptConfig.optimiser must be 'adam' or 'lbfgs', got {self.optimiser!r}")
        object.__setattr__(self, "learning_rate",
                           check_real("PolicyOptConfig.learning_rate", self.learning_rate, low=0))
        object.__setattr__(self, "remat", check_flag("PolicyOptConfig.remat", self.remat))


class PolicyOptInfo(NamedTuple):
    """best_return (): J of the returned params; best_restart (): its index;
    restart_returns (R,): best-seen J per restart (-inf if never finite);
    initial_returns (R,): J at each restart's initial params (NaN kept);
    return_trace (R, n_steps): J before each update."""

    best_return: jnp.ndarray
    best_restart: jnp.ndarray
    restart_returns: jnp.ndarray
    initial_returns: jnp.ndarray
    return_trace: jnp.ndarray


class RestartDistribution(NamedTuple):
    """What the random policy restarts are drawn from (policy-input coordinates,
    Dp = ``spec.state_dim`` dims; any field None: the default, module docstring).

    centre_mean: (Dp,) mean c of the RBF centres. centre_cov: (Dp, Dp) PSD
    covariance C of the centres. lengthscales: (Dp,) or (F, Dp) > 0, the
    restarts' RBF lengthscales ℓ (policy-input units). target_std: () > 0,
    σ_t of the pseudo-targets. A linear policy uses none of them
    (W, b ~ 0.1·N(0, 1)). Array leaves: vmappable like the start distribution.
    """

    centre_mean: Optional[jnp.ndarray] = None
    centre_cov: Optional[jnp.ndarray] = None
    lengthscales: Optional[jnp.ndarray] = None
    target_std: Optional[jnp.ndarray] = None


def _check_restarts(restarts: RestartDistribution, spec) -> None:
    if not isinstance(restarts, RestartDistribution):
        raise ValueError(f"restarts must be a RestartDistribution or None, got {type(restarts).__name__}")
    Dp, F = spec.state_dim, spec.action_dim
    if restarts.centre_mean is not None:
        check_shape("restarts.centre_mean (policy inputs)", restarts.centre_mean, (Dp,))
        check_finite("restarts.centre_mean", restarts.centre_mean)
    if restarts.centre_cov is not None:
        check_gaussian("restarts.centre_mean", restarts.centre_mean if restarts.centre_mean is not None
                       else jnp.zeros(Dp), "restarts.centre_cov", restarts.centre_cov, Dp)
    if restarts.lengthscales is not None:
        ls = restarts.lengthscales
        if np.ndim(ls) == 1:
            check_shape("restarts.lengthscales", ls, (Dp,))
        else:
            check_shape("restarts.lengthscales", ls, (F, Dp))
        check_positive("restarts.lengthscales", ls)
    if restarts.target_std is not None:
        check_shape("restarts.target_std", restarts.target_std, ())
        check_positive("restarts.target_std", restarts.target_std)


def select_best(values, params):
    """Pick the restart with the largest finite value.

    Args: values (R,); params: pytree with leading axis R.
    Returns: (index (), value (), params without the R axis). Non-finite
    values are treated as -inf (never chosen unless all are non-finite).
    """
    v = jnp.where(jnp.isfinite(values), values, -jnp.inf)
    i = jnp.argmax(v)
    return i, v[i], jax.tree_util.tree_map(lambda a: a[i], params)


def _random_inits(key, spec, m0, s0, R):
    keys = jax.random.split(key, R)
    init = policy_kind(spec).init
    return jax.vmap(lambda k: init(k, spec, m0, s0))(keys)


def restart_inits(key, spec: PolicySpec, m0, s0, n_restarts: int, restarts: Optional[RestartDistribution] = None,
                  inputs: Optional[TrigInputs] = None):
    """The ``n_restarts`` random initial policies :func:`optimise_policy` starts from
    (pytree with a leading axis R; jittable). m0 (D,), s0 (D, D): the start
    state; ``restarts``, ``inputs``: see the module docstring."""
    if inputs is not None:
        mz, sz, _ = trig_moments_core(m0, s0, inputs.angle_idx)
        P = np.asarray(inputs.policy_sel)
        m0, s0 = mz[P], sz[P][:, P]
    if restarts is None:
        return _random_inits(key, spec, m0, s0, n_restarts)
    dtype = m0.dtype
    cm = m0 if restarts.centre_mean is None else jnp.asarray(restarts.centre_mean, dtype)
    cc = s0 if restarts.centre_cov is None else jnp.asarray(restarts.centre_cov, dtype)
    inits = _random_inits(key, spec, cm, cc, n_restarts)
    if spec.kind != "rbf":
        return inits
    if restarts.lengthscales is not None:
        log_ell = jnp.broadcast_to(jnp.log(jnp.asarray(restarts.lengthscales, dtype)), (spec.action_dim, spec.state_dim))
        inits = inits._replace(log_lengthscales=jnp.broadcast_to(log_ell, inits.log_lengthscales.shape))
    if restarts.target_std is not None:
        inits = inits._replace(targets=inits.targets * (jnp.asarray(restarts.target_std, dtype) / 0.1))
    return inits


def _optimise_core(inits, gp_model, spec, m0, s0, target, weights, config, inputs=None):
    gp_model = pad_for_pair_sums(gp_model)  # once per optimisation, not per step

    def loss(p):
        return -expected_return_core(gp_model, spec, p, m0, s0, config.horizon, target, weights,
                                     config.remat, inputs)

    def one(p0):
        best_p, best_v, values = run_optimiser(loss, p0, config.n_steps, config.optimiser,
                                                config.learning_rate)
        return best_p, -best_v, -values[:-1], -values[0]

    best_p, rets, trace, init_rets = jax.vmap(one)(inits)
    i, v, params = select_best(rets, best_p)
    rets = jnp.where(jnp.isfinite(rets), rets, -jnp.inf)
    return params, PolicyOptInfo(v, i, rets, init_rets, trace)


_optimise_jit = jax.jit(_optimise_core, static_argnames=("spec", "config", "inputs"))


def optimise_policy(key, gp_model: GPModel, spec: PolicySpec, m0, s0, target, weights,
                    config: PolicyOptConfig = PolicyOptConfig(), init_params=None, *,
                    restarts: Optional[RestartDistribution] = None, inputs: Optional[TrigInputs] = None):
    """Maximise J(θ) = Σ_{t=1..T} E[r(x_t)] over policy parameters (jittable, vmappable).

    Args:
      key: PRNG key for the random restarts (:func:`restart_inits`).
      gp_model: dynamics GP (inputs [x, u] — or [z[gp_idx], u] with
        ``inputs`` — outputs Δx). spec: PolicySpec (``state_dim``: the
        policy's input width).
      m0 (D,), s0 (D, D): initial state distribution. target, weights: the
        reward's, (D,) and (D, D) or (D,) (with ``inputs``: of z, D + 2K).
        config: PolicyOptConfig (static).
      init_params: optional warm start (e.g. the previous trial's policy);
        it replaces restart 0.
      restarts: optional :class:`RestartDistribution` (default: the start
        distribution's, module docstring).
      inputs: optional :class:`~softpeg_jax.gp.trig.TrigInputs` (static), the
        policy's and the GP's (sin, cos) input features.
    Returns: (best params, PolicyOptInfo).
    Raises: ValueError naming the argument whose shape or value is wrong.
    Run in float64 (``jax_enable_x64``); the optimisation is compiled once per
    spec, config and shape; time it with ``jax.block_until_ready``.
    """
    D = spec.state_dim if inputs is None else inputs.state_dim
    check_gaussian("m0", m0, "s0", s0, D)
    # the dtype the loss is computed in (rollout_core's): restarts and best values carry it too
    dtype = rollout_dtype(gp_model, init_params, m0, s0)
    m0, s0 = jnp.asarray(m0, dtype), jnp.asarray(s0, dtype)
    target, weights = jnp.asarray(target, dtype), jnp.asarray(weights, dtype)
    if restarts is not None:
        _check_restarts(restarts, spec)
    inits = restart_inits(key, spec, m0, s0, config.n_restarts, restarts, inputs)
    if init_params is not None:
        validate_policy_params(spec, init_params)
        inits = jax.tree_util.tree_map(lambda a, b: a.at[0].set(jnp.asarray(b, a.dtype)), inits, init_params)
    validate_rollout_inputs(gp_model, spec, jax.tree_util.tree_map(lambda a: a[0], inits), m0, s0, target, weights,
                            names=("m0", "s0"), inputs=inputs)
    warn_float32("optimise_policy", gp_model.X, m0, s0)
    return _optimise_jit(inits, gp_model, spec, m0, s0, target, weights, config, inputs)
