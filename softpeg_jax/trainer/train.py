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
the caller. ``make_train`` returns a :class:`Trainer`; its main functions:

* ``init(key, env_params, prev) -> (Session, TrialMetrics[n_random])``
* ``learn_trial(session, env_params, prev) -> (Session, TrialMetrics)``
* ``train(key, env_params, prev) -> (Session, TrialMetrics[n_random + n_learning])``

The generic pieces (buffer, normalisation, guarded fit and improvement, the
observed start) are :mod:`softpeg_jax.pilco.learner`'s; the trial's steps for
several groups at once are :mod:`softpeg_jax.trainer.groups`'.

``prev`` carries the learned policy parameters of the earlier primitives (the
paper's sequential protocol: align starts where the learned fit ends); it is
``()`` for direct resets. ``train`` is ``init`` then ``learn_trial`` per trial
as one program. ``Trainer.stages`` are a trial's steps on their own: the sweep
driver runs them on every variant's sessions, trial by trial (so that it can
checkpoint in between), each learning trial as the stage programs of
:class:`softpeg_jax.pipeline.LearnPipeline` (``fit_dynamics`` and
``plan_from_model`` per variant, then :func:`act_groups`), and each random
trial through the same :func:`act_groups` program with ``random_plan``'s plans.
``Trainer.runs`` run a given policy, outside training (evaluation).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from softpeg_jax.envs import make_peg_env
from softpeg_jax.envs.primitives import success as success_condition
from softpeg_jax.trainer.episodes import EpisodeGroup, chain_episode, run_episodes
from softpeg_jax.trainer.groups import act_groups, init_groups, learn_groups, one, unone
from softpeg_jax.pilco.data import (
    Buffer, Normaliser, buffer_add, fit_normaliser, guarded_fit, guarded_improve,
    normalise_data, normalise_task, observed_start, tree_where,
)
from softpeg_jax.trainer.config import (
    START_MODES, START_STD_FLOOR, TrainConfig, make_policy_spec, variant_dims,
)
from softpeg_jax.trainer.trained import TrainedPolicy, trained_controller
from softpeg_jax.policy import init_policy
from softpeg_jax.reward import expected_reward

__all__ = [
    "START_MODES", "TrainConfig", "variant_dims", "make_policy_spec",
    "Session", "TrialMetrics", "TrialPlan", "TrialStages", "PolicyRuns", "Trainer",
    "make_train", "init_groups", "learn_groups", "act_groups",
]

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


class TrialStages(NamedTuple):
    """A trial's steps on their own, for drivers that run them as separate programs.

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

    new_session: Callable[..., tuple["Session", jax.Array]]
    random_split: Callable[..., tuple[jax.Array, jax.Array, jax.Array]]
    random_group: Callable[..., EpisodeGroup]
    finish_random: Callable[..., tuple["Session", "TrialMetrics"]]
    random_plan: Callable[..., "TrialPlan"]
    start_policy: Callable[..., "Session"]
    start_distribution: Callable[..., tuple[jax.Array, jax.Array]]
    fit_dynamics: Callable[..., Any]
    improve_policy: Callable[..., tuple["TrainedPolicy", jax.Array, jax.Array]]
    plan_from_model: Callable[..., "TrialPlan"]
    plan_trial: Callable[..., "TrialPlan"]
    trial_group: Callable[..., EpisodeGroup]
    finish_trial: Callable[..., tuple["Session", "TrialMetrics"]]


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
    episodes of a given policy (:class:`PolicyRuns`).
    """

    init: Callable[..., tuple["Session", "TrialMetrics"]]
    learn_trial: Callable[..., tuple["Session", "TrialMetrics"]]
    train: Callable[..., tuple["Session", "TrialMetrics"]]
    stages: TrialStages
    runs: PolicyRuns
    config: TrainConfig
    env: Any  # the PegEnv its episodes run in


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


# --------------------------------------------------------------------------- helpers


def _saturating_reward(x: jax.Array, target: jax.Array, weights: jax.Array) -> jax.Array:
    """Eq. (3) at a point: the expected reward with zero covariance (one formula)."""
    zero = jnp.zeros((x.shape[-1], x.shape[-1]), x.dtype)
    return expected_reward(x, zero, target, weights)[0]




def _buffer(session) -> Buffer:
    return Buffer(session.inputs, session.targets, session.mask)


# --------------------------------------------------------------------------- make_train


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
    env = make_peg_env(config.env) if env is None else env
    spec = config.spec
    dims = config.dims
    pspec = config.policy_spec
    T = config.T
    D, F = len(dims.state_idx), len(dims.action_idx)
    dtype = jnp.zeros(()).dtype  # float64 under jax_enable_x64

    target_full = jnp.asarray(spec.target, dtype)
    weights_full = jnp.asarray(spec.reward_weights, dtype)
    target = dims.select_state(target_full)
    weights = dims.select_state(weights_full)
    default_action = jnp.asarray(spec.default_action, dtype)
    act_low = dims.select_action(jnp.asarray(spec.action_low, dtype))
    act_high = dims.select_action(jnp.asarray(spec.action_high, dtype))
    m0 = dims.select_state(jnp.asarray(spec.init_mean, dtype))
    direct_std = dims.select_state(jnp.asarray(spec.init_std, dtype))
    s0 = jnp.diag(direct_std ** 2)
    start_floor = jnp.maximum(direct_std, dims.select_state(jnp.asarray(START_STD_FLOOR, dtype)))
    important = int(spec.important_idx)
    opt_config = dataclasses.replace(config.opt, horizon=T)

    prev_names = config.previous_primitives()
    prev_cfgs = tuple(dataclasses.replace(config, primitive=p, start="direct") for p in prev_names)

    def checked_prev(prev) -> tuple:
        """``prev`` as a tuple, one learned policy per earlier primitive of the protocol."""
        prev = tuple(prev)
        if len(prev) != len(prev_names):
            raise ValueError(
                f"{config.primitive} under the {config.start} protocol starts where {list(prev_names)} end: "
                f"prev must hold their {len(prev_names)} learned policies, got {len(prev)}")
        return prev

    # -- episodes: the reset, the earlier primitives' learned policies, then T steps
    def stage_controller(pcfg):
        """obs, policy of earlier primitive ``pcfg`` -> full action."""
        return lambda obs, policy: trained_controller(pcfg, policy, dtype)(obs)[0]

    episode = chain_episode(env, T, F, tuple(stage_controller(pc) for pc in prev_cfgs),
                            tuple(pc.T for pc in prev_cfgs), prev_names[0] if prev_names else config.primitive,
                            dtype, tuple(pc.spec for pc in prev_cfgs) + (spec,))

    def random_controller(obs, k, _):
        u = jax.random.uniform(k, (F,), dtype, act_low, act_high)
        return dims.embed_action(u, default_action), u

    def policy_final(obs, k, policy):
        return trained_controller(config, policy, dtype)(obs)

    def rollout(k_start, k_ep, env_params, prev, final, ctrl_args=None):
        """One session's episode: reset (direct, or the earlier primitives'
        policies ``prev`` run first), then T steps of ``final(obs, key, ctrl_args)
        -> (full action, selected action (F,))``.

        Returns ``(final EnvState, obs (T+1, 6), actions (T, F), ends (len(prev), 6))``
        (see :func:`~softpeg_jax.trainer.episodes.run_episodes`).
        """
        group = EpisodeGroup(episode, final, one(k_start), one(k_ep), one(checked_prev(prev)), one(ctrl_args))
        return unone(run_episodes(env, env_params, [group])[0])

    def record(session, obs, actions, learned, predicted, gp_info, nan):
        """Append a trial's T transitions to the buffer; compute its metrics."""
        x = dims.select_state(obs)  # (T+1, D)
        (inputs, targets, mask), finite = buffer_add(_buffer(session), x, actions, session.trial * T)
        error = jnp.abs(obs[-1, important] - target_full[important])
        real_return = jnp.sum(jax.vmap(lambda xt: _saturating_reward(xt, target, weights))(x[1:]))
        nan = nan | ~finite
        metrics = TrialMetrics(
            error=error,
            success=success_condition(spec, obs[-1]),  # Sec. III-B: the allowable error at T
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

    def no_gp_info():
        nan = jnp.asarray(jnp.nan, dtype)
        return (jnp.full((D, D + F), nan), jnp.full((D,), nan), jnp.full((D,), nan))

    # -- public functions -----------------------------------------------------------

    def random_split(session):
        """(next session key, episode start key, episode key) of a random trial."""
        return tuple(jax.random.split(session.key, 3))

    def random_group(k_start, k_ep, prev):
        """The :class:`EpisodeGroup` of B random trials (keys (B, ...), batched ``prev``)."""
        return EpisodeGroup(episode, random_controller, k_start, k_ep, checked_prev(prev), None)

    def finish_random(session, key, obs, actions):
        """Append a random trial's episode -> (Session, TrialMetrics)."""
        nan_pred = jnp.asarray(jnp.nan, dtype)
        return record(session._replace(key=key), obs, actions, False, nan_pred, no_gp_info(),
                      jnp.asarray(False))

    def new_session(key):
        """An empty session -> (Session, policy key for :func:`start_policy`)."""
        key, k_pol = jax.random.split(key)
        placeholder = TrainedPolicy(
            init_policy(k_pol, pspec, jnp.zeros(D, dtype), jnp.eye(D, dtype=dtype)),
            jnp.zeros(D, dtype), jnp.ones(D, dtype))
        session = Session(
            key=key,
            inputs=jnp.zeros((config.capacity, D + F), dtype),
            targets=jnp.zeros((config.capacity, D), dtype),
            mask=jnp.zeros((config.capacity,), bool),
            policy=placeholder,
            trial=jnp.zeros((), jnp.int32),
        )
        return session, k_pol

    def start_distribution(session):
        """(m0 (D,), S0 (D, D)) of PILCO's rollout, raw units: the primitive's direct-reset
        Gaussian, or under the sequential protocol the one observed in this session
        (the states where its ``session.trial`` episodes so far began, rows 0, T, 2T, …
        of the buffer; the std floored by the direct-reset one and START_STD_FLOOR)."""
        if not prev_names:
            return m0, s0
        return observed_start(_buffer(session), T, session.trial, start_floor)

    def start_policy(session, k_pol):
        """After the random trials: the state normalisation and the initial policy.

        The normalisation's shift is the start mean (:func:`start_distribution`);
        the policy's centres are drawn from the start Gaussian (in normalised
        coordinates) and its lengthscales start at 1, i.e. at the spread of the
        states the random trials visited.
        """
        start_mean, start_cov = start_distribution(session)
        scale = fit_normaliser(_buffer(session), start_mean).scale
        nm0, ns0, _, _ = normalised_problem(session, start_mean, scale)
        policy = TrainedPolicy(init_policy(k_pol, pspec, nm0, ns0 + jnp.eye(D, dtype=dtype)),
                               start_mean, scale)
        return session._replace(policy=policy)

    def init(key, env_params, prev=()):
        """New session: the random trials, then the state normalisation and initial policy
        (:func:`init_groups` on a batch of one)."""
        (out,) = init_groups([trainer], [one(key)], env_params, [one(tuple(prev))])
        return unone(out)

    def normalised_problem(session, shift, scale):
        """The session's m0, S0 (:func:`start_distribution`), target, W in x̃ = (x - shift)/scale."""
        start_mean, start_cov = start_distribution(session)
        return normalise_task(Normaliser(shift, scale), start_mean, start_cov, target, weights)

    def normalised_data(session):
        pol = session.policy
        return normalise_data(_buffer(session), Normaliser(pol.state_shift, pol.state_scale))

    def fit_dynamics(session, key=None, rows=None):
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
            if not isinstance(rows, int) or not 0 < rows <= config.capacity:
                raise ValueError(f"fit_dynamics: rows must be an int in [1, {config.capacity}], got {rows!r}")
            session = session._replace(inputs=session.inputs[:rows], targets=session.targets[:rows],
                                       mask=session.mask[:rows])
        X, Y = normalised_data(session)
        key = jax.random.split(session.key, 5)[1] if key is None else key
        return guarded_fit(key, X, Y, session.mask, config.gp)[0]

    def improve_policy(session, gp_model, key=None):
        """Optimise the policy against ``gp_model`` from the normalised start Gaussian.

        Returns ``(policy, predicted_return, ok)``: the new :class:`TrainedPolicy`
        (the session's old one where the optimisation failed numerically), the
        optimiser's best J(θ) and the finiteness flag ``ok``.
        """
        key = jax.random.split(session.key, 5)[2] if key is None else key
        nm0, ns0, ntarget, nweights = normalised_problem(session, session.policy.state_shift,
                                                         session.policy.state_scale)
        params, predicted, ok = guarded_improve(key, gp_model, pspec, nm0, ns0, ntarget, nweights,
                                                opt_config, session.policy.params)
        return session.policy._replace(params=params), predicted, ok

    def plan_from_model(session, gp_model):
        """The second half of ``plan_trial``: optimise the policy against ``gp_model``
        (``fit_dynamics(session)``, the same key) -> :class:`TrialPlan`."""
        key, _, k_opt, k_start, k_ep = jax.random.split(session.key, 5)
        params, predicted, ok = improve_policy(session, gp_model, k_opt)
        gp_info = (gp_model.lengthscales, gp_model.signal_var, gp_model.noise_var)
        return TrialPlan(key, k_start, k_ep, params, predicted, ok, gp_info, jnp.asarray(True))

    def random_plan(session):
        """The :class:`TrialPlan` of a random trial: :func:`random_split`'s keys,
        uniform random actions, no prediction (``finish_trial`` of it is
        ``finish_random``). Its shapes and dtypes are ``plan_from_model``'s, so
        ``jax.eval_shape`` of it stands in for the planning stage when the acting
        program is lowered first."""
        key, k_start, k_ep = random_split(session)
        return TrialPlan(key, k_start, k_ep, session.policy, jnp.asarray(jnp.nan, dtype), jnp.asarray(True),
                         no_gp_info(), jnp.asarray(False))

    def plan_trial(session):
        """The learning half of a trial: fit the GP, optimise the policy -> :class:`TrialPlan`."""
        return plan_from_model(session, fit_dynamics(session))

    def finish_trial(session, plan, obs, actions):
        """Append the episode of ``plan`` (obs (T+1, 6), actions (T, F)) -> (Session, TrialMetrics)."""
        return record(session._replace(key=plan.key, policy=plan.policy), obs, actions, plan.learned,
                      plan.predicted, plan.gp_info, ~plan.ok)

    def plan_final(obs, k, policy_and_learned):
        """``trial_group``'s controller: the plan's policy, or uniform random actions
        where the plan is a random one (both are computed; the policy's cost is
        small beside the MJX step)."""
        policy, learned = policy_and_learned
        return tree_where(learned, policy_final(obs, k, policy), random_controller(obs, k, None))

    def trial_group(plan, prev):
        """The :class:`EpisodeGroup` of B sessions' trials of the batched :class:`TrialPlan`
        ``plan``, learned or random (one program runs both: the MJX step is
        compiled once for the random and the learning trials)."""
        return EpisodeGroup(episode, plan_final, plan.k_start, plan.k_ep, checked_prev(prev),
                            (plan.policy, plan.learned))

    def episode_group(k_start, k_ep, prev, policy):
        """The :class:`EpisodeGroup` of B sessions running ``policy`` (batched
        :class:`TrainedPolicy`) from keys ``k_start``, ``k_ep`` (B, ...) after the
        earlier primitives' policies ``prev`` (tuple of batched policies)."""
        return EpisodeGroup(episode, policy_final, k_start, k_ep, checked_prev(prev), policy)

    def learn_trial(session, env_params, prev=()):
        """Fit GP → optimise policy → run it → append data → metrics
        (:func:`learn_groups` on a batch of one)."""
        (out,) = learn_groups([trainer], [one(session)], env_params, [one(tuple(prev))])
        return unone(out)

    def train(key, env_params, prev=()):
        """The whole session as one program: random trials, then the learning trials."""
        session, m_random = init(key, env_params, prev)
        session, m_learn = jax.lax.scan(
            lambda s, _: learn_trial(s, env_params, prev), session, None,
            length=config.n_learning_trials,
        )
        metrics = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), m_random, m_learn)
        return session, metrics

    def run_policy(params, env_params, key, prev=()):
        """Evaluate ``params`` for one trial (no learning): (final EnvState, obs, actions)."""
        k_start, k_ep = jax.random.split(key)
        return rollout(k_start, k_ep, env_params, prev, policy_final, params)[:3]

    def run_chain(params, env_params, key, prev=()):
        """One run of the chain of primitives that ends with this one (no learning).

        The same run as :func:`run_policy` (same key use); returns the
        observation at the end of every primitive of the chain,
        ``(len(prev) + 1, 6)``: the earlier ones (``prev``), then this one.
        """
        k_start, k_ep = jax.random.split(key)
        _, obs, _, ends = rollout(k_start, k_ep, env_params, prev, policy_final, params)
        return jnp.concatenate([ends, obs[-1:]], axis=0)

    # init and learn_trial refer to this name; the closures read it when called
    stages = TrialStages(new_session=new_session, random_split=random_split, random_group=random_group,
                         finish_random=finish_random, random_plan=random_plan, start_policy=start_policy,
                         start_distribution=start_distribution, fit_dynamics=fit_dynamics,
                         improve_policy=improve_policy, plan_from_model=plan_from_model,
                         plan_trial=plan_trial, trial_group=trial_group, finish_trial=finish_trial)
    runs = PolicyRuns(run_policy=run_policy, run_chain=run_chain, episode_group=episode_group)
    trainer = Trainer(init=init, learn_trial=learn_trial, train=train, stages=stages, runs=runs,
                      config=config, env=env)
    return trainer
