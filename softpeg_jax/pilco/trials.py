"""Whole PILCO trials against a system: pure JAX (``make_jax_trial``) or Python.

:func:`make_jax_trial` turns a :class:`~softpeg_jax.pilco.learner.Learner`
and a pure JAX system ``step(x, u, key) -> x_next`` into whole trials
(improve, act for T steps, add the data), each one pure function that
``jax.vmap`` runs for several sessions at once. :func:`run_python_rollout`
drives a system written in Python (numpy, gym-style) with the learner's
policy. :func:`trials_to_solve` summarises per-trial success of sessions.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .learner import Learner, LearnerState

__all__ = ["JaxTrials", "TrialLog", "make_jax_trial", "run_python_rollout", "trials_to_solve"]


class JaxTrials(NamedTuple):
    """Whole trials against a pure JAX system (:func:`make_jax_trial`); each is pure,
    jittable and vmappable over sessions (state, task, key with a leading axis).

    * ``episode(state, key, random) -> (states (T+1, D), actions (T, F))``:
      one episode with the policy (``random`` False, a static bool) or uniform
      random actions.
    * ``random_trial(state, key) -> (LearnerState, states, actions)``: a
      random episode, added to the buffer.
    * ``learn_trial(state, task, key) -> (LearnerState, ImproveInfo, states, actions)``:
      improve, then an episode of the new policy, added.
    * ``train(key, task, n_random, n_learning) -> (LearnerState, TrialLog)``
      (``n_*`` static ints): a whole session, the learning trials a ``lax.scan``.
    """

    episode: Callable
    random_trial: Callable
    learn_trial: Callable
    train: Callable


class TrialLog(NamedTuple):
    """Per learning trial (stacked): predicted_return, real_return (Σ_{t=1..T} r(z_t)
    of the episode), gp_ok, policy_ok, final_state (D,)."""

    predicted_return: jax.Array
    real_return: jax.Array
    gp_ok: jax.Array
    policy_ok: jax.Array
    final_state: jax.Array


def make_jax_trial(learner: Learner, reset: Callable, step: Callable) -> JaxTrials:
    """Trials of ``learner`` on a pure JAX system.

    Args:
      learner: from :func:`make_learner`.
      reset: ``reset(key) -> x0 (D,)``, a start state (drawn from the task's
        start distribution, ideally).
      step: ``step(x (D,), u (F,), key) -> x_next (D,)``, one control step
        (pure JAX; noise from ``key``).
    Returns: :class:`JaxTrials`.
    """
    T = learner.config.horizon

    def episode(state, key, random=False):
        k0, key = jax.random.split(key)
        x0 = reset(k0)

        def body(x, k):
            ka, ks = jax.random.split(k)
            u = learner.random_action(ka) if random else learner.act(state, x)  # random: static
            x_next = step(x, u, ks)
            return x_next, (x_next, u)

        _, (xs, us) = jax.lax.scan(body, x0, jax.random.split(key, T))
        return jnp.concatenate([x0[None], xs]), us

    def random_trial(state, key):
        states, actions = episode(state, key, True)
        return learner.add_rollout(state, states, actions), states, actions

    def learn_trial(state, task, key):
        state, info = learner.improve(state, task)
        states, actions = episode(state, key, False)
        return learner.add_rollout(state, states, actions), info, states, actions

    def train(key, task, n_random: int, n_learning: int):
        key, k_init = jax.random.split(key)
        state = learner.init(k_init, task)
        for k in jax.random.split(jax.random.fold_in(key, 0), n_random):
            state, _, _ = random_trial(state, k)

        def body(state, k):
            state, info, states, _ = learn_trial(state, task, k)
            log = TrialLog(info.predicted_return, learner.episode_return(states, task), info.gp_ok,
                           info.policy_ok, states[-1])
            return state, log

        return jax.lax.scan(body, state, jax.random.split(jax.random.fold_in(key, 1), n_learning))

    return JaxTrials(episode, random_trial, learn_trial, train)


def run_python_rollout(learner: Learner, state: LearnerState, reset: Callable, step: Callable,
                       random: bool = False, rng: Optional[np.random.Generator] = None, act=None):
    """One episode of a Python (numpy, gym-style) system; host loop, not jittable.

    Args:
      reset: ``reset() -> x0`` (D,). step: ``step(u (F,)) -> x_next`` (D,) or a
        tuple whose first entry is x_next (gym's ``(obs, reward, ...)``).
      random: uniform random actions in [−u_max, u_max] (from ``rng``).
      act: the jitted ``learner.act`` to reuse (default: jitted here, once per call).
    Returns: (states (T+1, D), actions (T, F)) numpy arrays for ``learner.add_rollout``.
    """
    cfg = learner.config
    rng = np.random.default_rng() if rng is None else rng
    act = jax.jit(learner.act) if act is None else act
    x = np.asarray(reset(), float).reshape(cfg.state_dim)
    states, actions = [x], []
    for _ in range(cfg.horizon):
        if random:
            u = rng.uniform(-np.asarray(cfg.u_max), np.asarray(cfg.u_max))
        else:
            u = np.asarray(act(state, x))
        out = step(u)
        x = np.asarray(out[0] if isinstance(out, tuple) else out, float).reshape(cfg.state_dim)
        states.append(x)
        actions.append(np.asarray(u, float).reshape(cfg.action_dim))
    return np.stack(states), np.stack(actions)


def trials_to_solve(solved) -> list[tuple[int | None, bool]]:
    """Per session: the first learning trial (1-based) whose episode solved the
    task, or None, and whether every later trial solved it too.

    Args: solved (trials, sessions) bool, one row per learning trial.
    Returns: one (first, stays) pair per session.
    """
    solved = np.asarray(solved, bool)
    if solved.ndim != 2:
        raise ValueError(f"solved must have shape (trials, sessions), got {solved.shape}")
    out = []
    for column in solved.T:
        hits = np.flatnonzero(column)
        first = int(hits[0]) + 1 if hits.size else None
        out.append((first, bool(first is not None and column[first - 1:].all())))
    return out
