"""PILCO learning sessions against the MJX peg-in-hole model: ``make_train(config)``.

One *session* learns one primitive (fit, align or insertion) in one dimensional
*variant* (``low``: the paper's lower dimensional system; ``full``: all of
x = [y, z, α, ẏ, ż, α̇], u = [ẏ_d, ż_d]; ``*_pos``: the same with positions
only, the paper's real-robot setting). A session is

1. ``n_random_trials`` trials with uniform random actions, then
2. ``n_learning_trials`` trials of: fit the GP dynamics on all data so far →
   optimise the policy from the start Gaussian → run it in the MJX model for T
   control steps → append the T transitions → record metrics.

The start Gaussian N(m0, S0) of PILCO's rollout is the primitive's measured
direct-reset distribution (``start='direct'``), or under ``start='sequential'``
(the earlier primitives' learned policies run first) the one observed in the
session: the mean and spread of the states where its episodes began so far,
the spread floored by the direct-reset one and :data:`START_STD_FLOOR`.

Everything is pure: the data buffer has a static capacity
``(n_random_trials + n_learning_trials) * T`` rows with a validity mask, the
trials are ``lax.scan`` s, seeds and environment parameters are ``vmap`` ped by
the caller. A session reads, top to bottom:

* :func:`~softpeg_jax.trainer.session.session_spec`: the
  :class:`~softpeg_jax.trainer.session.SessionSpec`, built once from the
  :class:`TrainConfig` and the ``PegEnv`` (target, reward weights, start distribution,
  bounds, episode plan, policy spec, dims);
* :func:`init_session`: a new session and its random trials, then the state
  normalisation and the initial policy (:mod:`.session`'s ``new_session``,
  ``start_policy``);
* :func:`learn_trial`: plan (:mod:`.stages`' ``fit_dynamics``,
  ``plan_from_model``), act (``trial_group``'s episodes), record
  (``finish_trial``);
* :func:`train_session`: ``init_session``, then ``learn_trial`` per trial (a ``lax.scan``).

Every function takes the spec first. ``make_train`` returns a :class:`Trainer`
whose functions are these with the spec bound (``functools.partial``):

* ``init(key, env_params, prev) -> (Session, TrialMetrics[n_random])``
* ``learn_trial(session, env_params, prev) -> (Session, TrialMetrics)``
* ``train(key, env_params, prev) -> (Session, TrialMetrics[n_random + n_learning])``

The generic pieces (buffer, normalisation, guarded fit and improvement, the
observed start) are :mod:`softpeg_jax.pilco.data`'s; the trial's steps for
several groups at once are :mod:`softpeg_jax.trainer.groups`'.

``prev`` carries the learned policy parameters of the earlier primitives (the
paper's sequential protocol: align starts where the learned fit ends); it is
``()`` for direct resets. ``Trainer.stages`` are a trial's steps on their own:
the sweep driver runs them on every variant's sessions, trial by trial (so
that it can checkpoint in between), each learning trial as the stage programs
of :class:`softpeg_jax.pipeline.LearnPipeline` (``fit_dynamics`` and
``plan_from_model`` per variant, then :func:`act_groups`), and each random
trial through the same :func:`act_groups` program with ``random_plan``'s
plans. ``Trainer.runs`` run a given policy, outside training (evaluation).
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from softpeg_jax.envs import make_peg_env
from softpeg_jax.trainer import stages as st
from softpeg_jax.trainer.config import (
    START_MODES, START_STD_FLOOR, TrainConfig, make_policy_spec, variant_dims,
)
from softpeg_jax.trainer.episodes import EpisodeGroup, run_episodes
from softpeg_jax.trainer.groups import act_groups, init_groups, learn_groups, one, unone
from softpeg_jax.trainer.session import (
    Session, SessionSpec, TrialMetrics, TrialPlan, checked_prev, new_session, session_spec,
    start_distribution, start_policy,
)
from softpeg_jax.trainer.trained import TrainedPolicy

__all__ = [
    "START_MODES", "START_STD_FLOOR", "TrainConfig", "variant_dims", "make_policy_spec",
    "Session", "SessionSpec", "TrialMetrics", "TrialPlan", "TrialStages", "PolicyRuns", "Trainer",
    "session_spec", "make_train", "trainer_of", "init_session", "learn_trial", "train_session",
    "run_policy", "run_chain",
    "init_groups", "learn_groups", "act_groups",
]

# --------------------------------------------------------------------------- the Trainer


class TrialStages(NamedTuple):
    """A trial's steps on their own, for drivers that run them as separate programs
    (:mod:`softpeg_jax.trainer.session` and :mod:`softpeg_jax.trainer.stages`, the spec bound).

    A learning trial is ``plan_trial`` (= ``plan_from_model(session,
    fit_dynamics(session))``: GP fit, then ``improve_policy``) → the episode of
    ``trial_group(plan, prev)`` (batched; see
    :func:`~softpeg_jax.trainer.episodes.run_episodes`, which runs several
    groups on one MJX step) → ``finish_trial``. A session starts with
    ``new_session`` → random trials (``random_split`` → the episode of
    ``random_group`` → ``finish_random``; or ``random_plan`` through the
    learning trial's ``trial_group`` / ``finish_trial``) → ``start_policy``.
    ``start_distribution(session)`` is the (m0, S0) PILCO plans from.
    """

    new_session: Callable[..., tuple[Session, jax.Array]]
    random_split: Callable[..., tuple[jax.Array, jax.Array, jax.Array]]
    random_group: Callable[..., EpisodeGroup]
    finish_random: Callable[..., tuple[Session, TrialMetrics]]
    random_plan: Callable[..., TrialPlan]
    start_policy: Callable[..., Session]
    start_distribution: Callable[..., tuple[jax.Array, jax.Array]]
    fit_dynamics: Callable[..., Any]
    improve_policy: Callable[..., tuple[TrainedPolicy, jax.Array, jax.Array]]
    plan_from_model: Callable[..., TrialPlan]
    plan_trial: Callable[..., TrialPlan]
    trial_group: Callable[..., EpisodeGroup]
    finish_trial: Callable[..., tuple[Session, TrialMetrics]]


class PolicyRuns(NamedTuple):
    """Episodes of a given policy, outside training (evaluation, deployment checks).

    ``run_policy(params, env_params, key, prev)`` -> (final EnvState, obs (T+1, 6),
    actions (T, F)); ``run_chain(...)`` -> the observation at the end of every
    primitive of the chain (len(prev) + 1, 6); ``episode_group(k_start, k_ep,
    prev, policy)`` -> the :class:`EpisodeGroup` of a batch of such runs.
    """

    run_policy: Callable[..., tuple[Any, jax.Array, jax.Array]]
    run_chain: Callable[..., jax.Array]
    episode_group: Callable[..., EpisodeGroup]


class Trainer(NamedTuple):
    """The pure functions of one learning session (see :func:`make_train`).

    ``init(key, env_params, prev)`` -> (Session, TrialMetrics[n_random]);
    ``learn_trial(session, env_params, prev)`` -> (Session, TrialMetrics);
    ``train(key, env_params, prev)`` -> (Session, TrialMetrics[n_trials]) in one
    program; ``stages``: a trial's steps (:class:`TrialStages`); ``runs``:
    episodes of a given policy (:class:`PolicyRuns`); ``spec``: the
    :class:`SessionSpec` they are bound to.
    """

    init: Callable[..., tuple[Session, TrialMetrics]]
    learn_trial: Callable[..., tuple[Session, TrialMetrics]]
    train: Callable[..., tuple[Session, TrialMetrics]]
    stages: TrialStages
    runs: PolicyRuns
    config: TrainConfig
    env: Any  # the PegEnv its episodes run in
    spec: SessionSpec


# --------------------------------------------------------------------------- a session


def init_session(spec: SessionSpec, key: jax.Array, env_params, prev=()) -> tuple[Session, TrialMetrics]:
    """New session: the random trials, then the state normalisation and initial policy
    (:func:`init_groups` on a batch of one) -> (Session, TrialMetrics (n_random_trials, ...))."""
    (out,) = init_groups([trainer_of(spec)], [one(key)], env_params, [one(tuple(prev))])
    return unone(out)


def learn_trial(spec: SessionSpec, session: Session, env_params, prev=()) -> tuple[Session, TrialMetrics]:
    """Fit GP → optimise policy → run it → append data → metrics
    (:func:`learn_groups` on a batch of one)."""
    (out,) = learn_groups([trainer_of(spec)], [one(session)], env_params, [one(tuple(prev))])
    return unone(out)


def train_session(spec: SessionSpec, key: jax.Array, env_params, prev=()) -> tuple[Session, TrialMetrics]:
    """The whole session as one program: random trials, then the learning trials
    -> (Session, TrialMetrics (n_random_trials + n_learning_trials, ...))."""
    session, m_random = init_session(spec, key, env_params, prev)
    session, m_learn = jax.lax.scan(
        lambda s, _: learn_trial(spec, s, env_params, prev), session, None,
        length=spec.config.n_learning_trials,
    )
    metrics = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), m_random, m_learn)
    return session, metrics


# --------------------------------------------------------------------------- a given policy


def _policy_episode(spec: SessionSpec, params: TrainedPolicy, env_params, key, prev):
    """One episode of ``params`` after the earlier primitives' policies ``prev``:
    ``(final EnvState, obs (T+1, 6), actions (T, F), ends (len(prev), 6))``
    (see :func:`~softpeg_jax.trainer.episodes.run_episodes`)."""
    k_start, k_ep = jax.random.split(key)
    group = EpisodeGroup(spec.episode, functools.partial(st.learned_controller, spec), one(k_start), one(k_ep),
                         one(checked_prev(spec, prev)), one(params))
    return unone(run_episodes(spec.env, env_params, [group])[0])


def run_policy(spec: SessionSpec, params: TrainedPolicy, env_params, key, prev=()):
    """Evaluate ``params`` for one trial (no learning): (final EnvState, obs (T+1, 6), actions (T, F))."""
    return _policy_episode(spec, params, env_params, key, prev)[:3]


def run_chain(spec: SessionSpec, params: TrainedPolicy, env_params, key, prev=()) -> jax.Array:
    """One run of the chain of primitives that ends with this one (no learning).

    The same run as :func:`run_policy` (same key use); returns the
    observation at the end of every primitive of the chain,
    ``(len(prev) + 1, 6)``: the earlier ones (``prev``), then this one.
    """
    _, obs, _, ends = _policy_episode(spec, params, env_params, key, prev)
    return jnp.concatenate([ends, obs[-1:]], axis=0)


# --------------------------------------------------------------------------- make_train


def trainer_of(spec: SessionSpec) -> Trainer:
    """The :class:`Trainer` of ``spec``: this module's, :mod:`.session`'s and
    :mod:`.stages`' functions with the spec bound."""
    bind = lambda f: functools.partial(f, spec)  # noqa: E731
    stages = TrialStages(
        new_session=bind(new_session), random_split=bind(st.random_split), random_group=bind(st.random_group),
        finish_random=bind(st.finish_random), random_plan=bind(st.random_plan),
        start_policy=bind(start_policy), start_distribution=bind(start_distribution),
        fit_dynamics=bind(st.fit_dynamics), improve_policy=bind(st.improve_policy),
        plan_from_model=bind(st.plan_from_model), plan_trial=bind(st.plan_trial),
        trial_group=bind(st.trial_group), finish_trial=bind(st.finish_trial))
    runs = PolicyRuns(run_policy=bind(run_policy), run_chain=bind(run_chain),
                      episode_group=bind(st.episode_group))
    return Trainer(init=bind(init_session), learn_trial=bind(learn_trial), train=bind(train_session),
                   stages=stages, runs=runs, config=spec.config, env=spec.env, spec=spec)


def make_train(config: TrainConfig, env=None) -> Trainer:
    """Build the pure functions of one learning session described by ``config``.

    Args:
      config: static session description.
      env: a ``PegEnv`` to reuse (defaults to ``make_peg_env(config.env)``).

    Returns:
      A :class:`Trainer`; every function is pure, jit- and vmap-able. ``prev`` is
      a tuple with one policy-parameter pytree per primitive of
      ``config.previous_primitives()`` (empty for ``start='direct'``).
    """
    return trainer_of(session_spec(config, make_peg_env(config.env) if env is None else env))
