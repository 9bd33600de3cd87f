"""The stages of a trial, as pure functions of a :class:`~.session.SessionSpec` and a session.

A learning trial of one session, top to bottom:

1. plan: :func:`fit_dynamics` (the GP on the session's data, normalised),
   then :func:`plan_from_model` (:func:`improve_policy` against it, and the
   episode's keys) -> :class:`~.session.TrialPlan`; :func:`plan_trial` is the two;
2. act: :func:`trial_group`, the :class:`~softpeg_jax.trainer.episodes.EpisodeGroup`
   of a batch of plans, run with other groups' by
   :func:`~softpeg_jax.trainer.episodes.run_episodes` (one MJX step);
3. record: :func:`finish_trial` appends the episode's T transitions and
   computes the :class:`~.session.TrialMetrics`.

A random trial is :func:`random_split` -> the episode of :func:`random_group`
-> :func:`finish_random`, or :func:`random_plan` through :func:`trial_group` and
:func:`finish_trial`. :func:`episode_group` runs a given policy (evaluation).
The controllers an episode calls, ``(spec, obs (6,), key, args) -> (full action
(2,), selected action (F,))``, are :func:`random_controller`,
:func:`learned_controller` and :func:`plan_controller`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from softpeg_jax.envs.primitives import success as success_condition
from softpeg_jax.pilco.data import (
    Normaliser, buffer_add, guarded_fit, guarded_improve, normalise_data, tree_where,
)
from softpeg_jax.reward import expected_reward
from softpeg_jax.trainer.episodes import EpisodeGroup
from softpeg_jax.trainer.session import (
    Session, SessionSpec, TrialMetrics, TrialPlan, checked_prev, normalised_problem, session_buffer,
)
from softpeg_jax.trainer.trained import TrainedPolicy, trained_controller

__all__ = [
    "random_controller", "learned_controller", "plan_controller",
    "random_split", "random_group", "finish_random", "random_plan", "no_gp_info",
    "fit_dynamics", "improve_policy", "plan_from_model", "plan_trial",
    "trial_group", "episode_group", "record_trial", "finish_trial",
]

# --------------------------------------------------------------------------- controllers


def random_controller(spec: SessionSpec, obs, k, _):
    """Uniform random actions in the primitive's bounds (``obs`` unused)."""
    u = jax.random.uniform(k, (spec.F,), spec.dtype, spec.action_low, spec.action_high)
    return spec.dims.embed_action(u, spec.default_action), u


def learned_controller(spec: SessionSpec, obs, k, policy: TrainedPolicy):
    """The actions of ``policy`` at ``obs`` (``k`` unused)."""
    return trained_controller(spec.config, policy, spec.dtype)(obs)


def plan_controller(spec: SessionSpec, obs, k, policy_and_learned):
    """:func:`trial_group`'s controller: the plan's policy, or uniform random actions
    where the plan is a random one (both are computed; the policy's cost is
    small beside the MJX step)."""
    policy, learned = policy_and_learned
    return tree_where(learned, learned_controller(spec, obs, k, policy), random_controller(spec, obs, k, None))


# --------------------------------------------------------------------------- random trials


def random_split(spec: SessionSpec, session: Session):
    """(next session key, episode start key, episode key) of a random trial."""
    return tuple(jax.random.split(session.key, 3))


def random_group(spec: SessionSpec, k_start, k_ep, prev) -> EpisodeGroup:
    """The :class:`EpisodeGroup` of B random trials (keys (B, ...), batched ``prev``)."""
    return EpisodeGroup(spec.episode, functools.partial(random_controller, spec), k_start, k_ep,
                        checked_prev(spec, prev), None)


def no_gp_info(spec: SessionSpec) -> tuple:
    """The ``gp_info`` of a trial without a GP: nan lengthscales (D, D+F), variances (D,)."""
    nan = jnp.asarray(jnp.nan, spec.dtype)
    D, F = spec.D, spec.F
    return (jnp.full((D, D + F), nan), jnp.full((D,), nan), jnp.full((D,), nan))


def finish_random(spec: SessionSpec, session: Session, key, obs, actions):
    """Append a random trial's episode (obs (T+1, 6), actions (T, F)) -> (Session, TrialMetrics)."""
    nan_pred = jnp.asarray(jnp.nan, spec.dtype)
    return record_trial(spec, session._replace(key=key), obs, actions, False, nan_pred, no_gp_info(spec),
                        jnp.asarray(False))


def random_plan(spec: SessionSpec, session: Session) -> TrialPlan:
    """The :class:`TrialPlan` of a random trial: :func:`random_split`'s keys,
    uniform random actions, no prediction (``finish_trial`` of it is
    ``finish_random``). Its shapes and dtypes are ``plan_from_model``'s, so
    ``jax.eval_shape`` of it stands in for the planning stage when the acting
    program is lowered first."""
    key, k_start, k_ep = random_split(spec, session)
    return TrialPlan(key, k_start, k_ep, session.policy, jnp.asarray(jnp.nan, spec.dtype), jnp.asarray(True),
                     no_gp_info(spec), jnp.asarray(False))


# --------------------------------------------------------------------------- plan


def fit_dynamics(spec: SessionSpec, session: Session, key=None, rows=None):
    """GP dynamics on the session's data in normalised coordinates -> ``GPModel``
    (default key: the one ``plan_trial`` uses).

    ``rows`` (static int): fit on the buffer's first ``rows`` rows only, a
    GP of ``rows`` points. The buffer fills from the front, ``T`` rows a
    trial, so with ``rows >= session.trial * T`` nothing is left out and
    the model is the full-capacity one's, without its masked rows, to
    rounding; its cost (and the policy optimisation's against it) follows
    ``rows`` instead of the capacity. Which rows are filled is data, not
    checked here: the caller picks ``rows`` from the trial count
    (``softpeg_jax.pipeline.LearnPipeline``)."""
    if rows is not None:
        if not isinstance(rows, int) or not 0 < rows <= spec.capacity:
            raise ValueError(f"fit_dynamics: rows must be an int in [1, {spec.capacity}], got {rows!r}")
        session = session._replace(inputs=session.inputs[:rows], targets=session.targets[:rows],
                                   mask=session.mask[:rows])
    pol = session.policy
    X, Y = normalise_data(session_buffer(session), Normaliser(pol.state_shift, pol.state_scale))
    key = jax.random.split(session.key, 5)[1] if key is None else key
    return guarded_fit(key, X, Y, session.mask, spec.gp)[0]


def improve_policy(spec: SessionSpec, session: Session, gp_model, key=None):
    """Optimise the policy against ``gp_model`` from the normalised start Gaussian.

    Returns ``(policy, predicted_return, ok)``: the new :class:`TrainedPolicy`
    (the session's old one where the optimisation failed numerically), the
    optimiser's best J(θ) and the finiteness flag ``ok``.
    """
    key = jax.random.split(session.key, 5)[2] if key is None else key
    nm0, ns0, ntarget, nweights = normalised_problem(spec, session, session.policy.state_shift,
                                                     session.policy.state_scale)
    params, predicted, ok = guarded_improve(key, gp_model, spec.policy, nm0, ns0, ntarget, nweights,
                                            spec.opt, session.policy.params)
    return session.policy._replace(params=params), predicted, ok


def plan_from_model(spec: SessionSpec, session: Session, gp_model) -> TrialPlan:
    """The second half of ``plan_trial``: optimise the policy against ``gp_model``
    (``fit_dynamics(session)``, the same key) -> :class:`TrialPlan`."""
    key, _, k_opt, k_start, k_ep = jax.random.split(session.key, 5)
    policy, predicted, ok = improve_policy(spec, session, gp_model, k_opt)
    gp_info = (gp_model.lengthscales, gp_model.signal_var, gp_model.noise_var)
    return TrialPlan(key, k_start, k_ep, policy, predicted, ok, gp_info, jnp.asarray(True))


def plan_trial(spec: SessionSpec, session: Session) -> TrialPlan:
    """The learning half of a trial: fit the GP, optimise the policy -> :class:`TrialPlan`."""
    return plan_from_model(spec, session, fit_dynamics(spec, session))


# --------------------------------------------------------------------------- act


def trial_group(spec: SessionSpec, plan: TrialPlan, prev) -> EpisodeGroup:
    """The :class:`EpisodeGroup` of B sessions' trials of the batched :class:`TrialPlan`
    ``plan``, learned or random (one program runs both: the MJX step is
    compiled once for the random and the learning trials)."""
    return EpisodeGroup(spec.episode, functools.partial(plan_controller, spec), plan.k_start, plan.k_ep,
                        checked_prev(spec, prev), (plan.policy, plan.learned))


def episode_group(spec: SessionSpec, k_start, k_ep, prev, policy: TrainedPolicy) -> EpisodeGroup:
    """The :class:`EpisodeGroup` of B sessions running ``policy`` (batched
    :class:`TrainedPolicy`) from keys ``k_start``, ``k_ep`` (B, ...) after the
    earlier primitives' policies ``prev`` (tuple of batched policies)."""
    return EpisodeGroup(spec.episode, functools.partial(learned_controller, spec), k_start, k_ep,
                        checked_prev(spec, prev), policy)


# --------------------------------------------------------------------------- record


def _saturating_reward(x: jax.Array, target: jax.Array, weights: jax.Array) -> jax.Array:
    """Eq. (3) at a point: the expected reward with zero covariance (one formula)."""
    zero = jnp.zeros((x.shape[-1], x.shape[-1]), x.dtype)
    return expected_reward(x, zero, target, weights)[0]


def record_trial(spec: SessionSpec, session: Session, obs, actions, learned, predicted, gp_info, nan):
    """Append a trial's T transitions (obs (T+1, 6), actions (T, F)) to the buffer;
    compute its metrics -> (Session, TrialMetrics)."""
    x = spec.dims.select_state(obs)  # (T+1, D)
    (inputs, targets, mask), finite = buffer_add(session_buffer(session), x, actions, session.trial * spec.T)
    error = jnp.abs(obs[-1, spec.important] - spec.target_obs[spec.important])
    real_return = jnp.sum(jax.vmap(lambda xt: _saturating_reward(xt, spec.target, spec.weights))(x[1:]))
    nan = nan | ~finite
    metrics = TrialMetrics(
        error=error,
        success=success_condition(spec.primitive, obs[-1]),  # Sec. III-B: the allowable error at T
        real_return=real_return,
        predicted_return=predicted,
        lengthscales=gp_info[0],
        signal_var=gp_info[1],
        noise_var=gp_info[2],
        nan=nan,
        final_obs=obs[-1],
        learned=jnp.asarray(learned),
    )
    return session._replace(inputs=inputs, targets=targets, mask=mask, trial=session.trial + 1), metrics


def finish_trial(spec: SessionSpec, session: Session, plan: TrialPlan, obs, actions):
    """Append the episode of ``plan`` (obs (T+1, 6), actions (T, F)) -> (Session, TrialMetrics)."""
    return record_trial(spec, session._replace(key=plan.key, policy=plan.policy), obs, actions, plan.learned,
                        plan.predicted, plan.gp_info, ~plan.ok)
