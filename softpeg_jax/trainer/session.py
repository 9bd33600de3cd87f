"""A learning session's description and carry, and how it starts.

:class:`SessionSpec` is what a session is built from, once per
:class:`~softpeg_jax.trainer.config.TrainConfig` and env
(:func:`session_spec`): the variant's dimensions and policy spec, the
primitive's target, reward weights, action bounds and direct-reset start
Gaussian in the variant's coordinates, the protocol's earlier primitives and
the :class:`~softpeg_jax.trainer.episodes.EpisodePlan` of a trial's episode.
:class:`Session` is the carry of one session, :class:`TrialMetrics` what a
trial records and :class:`TrialPlan` what is decided before a trial's episode.

The functions here start a session: :func:`new_session` (an empty buffer),
:func:`start_distribution` (the Gaussian PILCO plans from) and
:func:`start_policy` (the normalisation and initial policy after the random
trials). The trial's stages are :mod:`softpeg_jax.trainer.stages`'.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from softpeg_jax.dims import DimSelection
from softpeg_jax.envs.primitives import PrimitiveSpec
from softpeg_jax.gp.fit import GPFitConfig
from softpeg_jax.pilco.data import Buffer, Normaliser, fit_normaliser, normalise_task, observed_start
from softpeg_jax.pilco.optimise import PolicyOptConfig
from softpeg_jax.policy import PolicySpec, init_policy
from softpeg_jax.trainer.config import START_STD_FLOOR, TrainConfig
from softpeg_jax.trainer.episodes import EpisodePlan, chain_episode
from softpeg_jax.trainer.trained import TrainedPolicy, trained_controller

__all__ = ["Session", "TrialMetrics", "TrialPlan", "SessionSpec", "session_spec", "checked_prev",
           "session_buffer", "new_session", "start_distribution", "normalised_problem", "start_policy"]

# --------------------------------------------------------------------------- pytrees


class Session(NamedTuple):
    """The carry of one learning session (all leaves arrays; vmappable).

    Shapes: C = capacity rows, D = state dims, F = action dims of the variant.
    """

    key: jax.Array  # PRNG key
    inputs: jax.Array  # (C, D + F) GP training inputs [x_t, u_t]
    targets: jax.Array  # (C, D) GP targets x_{t+1} - x_t
    mask: jax.Array  # (C,) bool, valid rows
    policy: TrainedPolicy
    trial: jax.Array  # () int32, trials recorded so far


class TrialMetrics(NamedTuple):
    """What one trial of one session records (scan outputs stack a leading trial axis)."""

    error: jax.Array  # () |x_T[important] - x_d[important]|, m or rad
    success: jax.Array  # () bool, the primitive's success condition at T (its box included)
    real_return: jax.Array  # () Σ_{t=1..T} r(x_t) on the observed states
    predicted_return: jax.Array  # () J(θ) the optimiser predicted (nan for random trials)
    lengthscales: jax.Array  # (D, D + F) GP lengthscales per output (raw units)
    signal_var: jax.Array  # (D,)
    noise_var: jax.Array  # (D,)
    nan: jax.Array  # () bool, a numerical failure was caught this trial
    final_obs: jax.Array  # (6,) full observation at T
    learned: jax.Array  # () bool, False for random trials


class TrialPlan(NamedTuple):
    """What ``plan_trial`` decides before a learning trial's episode (one session);
    ``random_plan`` makes one for a random trial (``learned`` False)."""

    key: jax.Array  # the session's next key
    k_start: jax.Array  # episode start key
    k_ep: jax.Array  # episode key
    policy: TrainedPolicy  # the policy to run (the old one where the optimisation failed)
    predicted: jax.Array  # () J(θ) the optimiser predicted
    ok: jax.Array  # () bool, the optimisation stayed finite
    gp_info: tuple  # (lengthscales (D, D+F), signal_var (D,), noise_var (D,))
    learned: jax.Array  # () bool: act with ``policy`` (False: uniform random actions)


# --------------------------------------------------------------------------- the spec


@dataclasses.dataclass(frozen=True, eq=False)
class SessionSpec:
    """What every function of a session reads, built once by :func:`session_spec`.

    Static (Python) values and constant arrays; the arrays are in the session's
    float ``dtype`` and, unless named ``*_obs``, in the variant's selected
    coordinates (D state dims, F action dims). Not a pytree: the functions
    bind it (``functools.partial``) and read it while tracing; two specs are
    equal only if they are the same object (it holds arrays and the env).

    Attributes:
      config: the :class:`TrainConfig`. env: the ``PegEnv`` the episodes run in.
      primitive: the primitive's :class:`PrimitiveSpec`. dims: the variant's
        state/action selection. policy: its RBF :class:`PolicySpec`.
      T: control steps per trial. D, F: state and action dims. capacity: buffer
        rows, ``config.capacity``. dtype: float dtype (float64 under x64).
      target_obs: (6,) the primitive's target in the full observation.
      target, weights: (D,) target x_d and reward weights W (Eq. 3).
      default_action: (2,) the full command on the action dims not learned.
      action_low, action_high: (F,) uniform random actions' bounds, m/s.
      start_mean, start_cov: (D,), (D, D) the direct-reset start Gaussian.
      start_floor: (D,) the floor of an observed start's std (the direct-reset
        std and :data:`START_STD_FLOOR`).
      important: the index into the observation whose error at T is recorded.
      gp, opt: GP fit and policy optimisation budgets (``opt.horizon`` = T).
      prev_names: the primitives run before this one (``()`` for direct resets).
      episode: the :class:`EpisodePlan` of a trial's episode.
    """

    config: TrainConfig
    env: Any
    primitive: PrimitiveSpec
    dims: DimSelection
    policy: PolicySpec
    T: int
    D: int
    F: int
    capacity: int
    dtype: Any
    target_obs: jax.Array
    target: jax.Array
    weights: jax.Array
    default_action: jax.Array
    action_low: jax.Array
    action_high: jax.Array
    start_mean: jax.Array
    start_cov: jax.Array
    start_floor: jax.Array
    important: int
    gp: GPFitConfig
    opt: PolicyOptConfig
    prev_names: tuple[str, ...]
    episode: EpisodePlan


def _earlier_action(config: TrainConfig, dtype, obs: jax.Array, policy: TrainedPolicy) -> jax.Array:
    """The full action (2,) of an earlier primitive's learned ``policy`` at ``obs`` (6,)."""
    return trained_controller(config, policy, dtype)(obs)[0]


def _episode_plan(config: TrainConfig, env, dtype) -> EpisodePlan:
    """A trial's episode: the reset, the earlier primitives' learned policies, then T steps."""
    prev_names = config.previous_primitives()
    prev_cfgs = tuple(dataclasses.replace(config, primitive=p, start="direct") for p in prev_names)
    return chain_episode(env, config.T, len(config.dims.action_idx),
                         tuple(functools.partial(_earlier_action, pc, dtype) for pc in prev_cfgs),
                         tuple(pc.T for pc in prev_cfgs), prev_names[0] if prev_names else config.primitive,
                         dtype, tuple(pc.spec for pc in prev_cfgs) + (config.spec,))


def session_spec(config: TrainConfig, env) -> SessionSpec:
    """The :class:`SessionSpec` of ``config`` whose episodes run in the ``PegEnv`` ``env``."""
    spec, dims = config.spec, config.dims
    dtype = jnp.zeros(()).dtype  # float64 under jax_enable_x64
    state = lambda values: dims.select_state(jnp.asarray(values, dtype))  # noqa: E731
    action = lambda values: dims.select_action(jnp.asarray(values, dtype))  # noqa: E731
    direct_std = state(spec.init_std)
    return SessionSpec(
        config=config, env=env, primitive=spec, dims=dims, policy=config.policy_spec,
        T=config.T, D=len(dims.state_idx), F=len(dims.action_idx), capacity=config.capacity, dtype=dtype,
        target_obs=jnp.asarray(spec.target, dtype), target=state(spec.target),
        weights=state(spec.reward_weights), default_action=jnp.asarray(spec.default_action, dtype),
        action_low=action(spec.action_low), action_high=action(spec.action_high),
        start_mean=state(spec.init_mean), start_cov=jnp.diag(direct_std ** 2),
        start_floor=jnp.maximum(direct_std, state(START_STD_FLOOR)),
        important=int(spec.important_idx), gp=config.gp,
        opt=dataclasses.replace(config.opt, horizon=config.T),
        prev_names=config.previous_primitives(), episode=_episode_plan(config, env, dtype))


def checked_prev(spec: SessionSpec, prev) -> tuple:
    """``prev`` as a tuple, one learned policy per earlier primitive of the protocol."""
    prev = tuple(prev)
    names = spec.prev_names
    if len(prev) != len(names):
        raise ValueError(
            f"{spec.config.primitive} under the {spec.config.start} protocol starts where {list(names)} end: "
            f"prev must hold their {len(names)} learned policies, got {len(prev)}")
    return prev


# --------------------------------------------------------------------------- a session's start


def session_buffer(session: Session) -> Buffer:
    """The session's transition :class:`Buffer` (C rows)."""
    return Buffer(session.inputs, session.targets, session.mask)


def new_session(spec: SessionSpec, key: jax.Array) -> tuple[Session, jax.Array]:
    """An empty session -> (Session, policy key for :func:`start_policy`)."""
    D, F, dtype = spec.D, spec.F, spec.dtype
    key, k_pol = jax.random.split(key)
    placeholder = TrainedPolicy(
        init_policy(k_pol, spec.policy, jnp.zeros(D, dtype), jnp.eye(D, dtype=dtype)),
        jnp.zeros(D, dtype), jnp.ones(D, dtype))
    session = Session(
        key=key,
        inputs=jnp.zeros((spec.capacity, D + F), dtype),
        targets=jnp.zeros((spec.capacity, D), dtype),
        mask=jnp.zeros((spec.capacity,), bool),
        policy=placeholder,
        trial=jnp.zeros((), jnp.int32),
    )
    return session, k_pol


def start_distribution(spec: SessionSpec, session: Session) -> tuple[jax.Array, jax.Array]:
    """(m0 (D,), S0 (D, D)) of PILCO's rollout, raw units: the primitive's direct-reset
    Gaussian, or under the sequential protocol the one observed in this session
    (the states where its ``session.trial`` episodes so far began, rows 0, T, 2T, …
    of the buffer; the std floored by ``spec.start_floor``)."""
    if not spec.prev_names:
        return spec.start_mean, spec.start_cov
    return observed_start(session_buffer(session), spec.T, session.trial, spec.start_floor)


def normalised_problem(spec: SessionSpec, session: Session, shift: jax.Array, scale: jax.Array):
    """The session's m0 (D,), S0 (D, D) (:func:`start_distribution`), target (D,) and
    W (D,) in x̃ = (x - shift) / scale."""
    start_mean, start_cov = start_distribution(spec, session)
    return normalise_task(Normaliser(shift, scale), start_mean, start_cov, spec.target, spec.weights)


def start_policy(spec: SessionSpec, session: Session, k_pol: jax.Array) -> Session:
    """After the random trials: the state normalisation and the initial policy.

    The normalisation's shift is the start mean (:func:`start_distribution`);
    the policy's centres are drawn from the start Gaussian (in normalised
    coordinates) and its lengthscales start at 1, i.e. at the spread of the
    states the random trials visited.
    """
    start_mean, start_cov = start_distribution(spec, session)
    scale = fit_normaliser(session_buffer(session), start_mean).scale
    nm0, ns0, _, _ = normalised_problem(spec, session, start_mean, scale)
    policy = TrainedPolicy(init_policy(k_pol, spec.policy, nm0, ns0 + jnp.eye(spec.D, dtype=spec.dtype)),
                           start_mean, scale)
    return session._replace(policy=policy)
