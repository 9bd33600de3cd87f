"""A trial's steps for several groups of sessions at once (e.g. the variants of a sweep).

Every group's episodes run on one batched MJX step
(:func:`~softpeg_jax.trainer.episodes.run_episodes`); ``Trainer.init`` and
``Trainer.learn_trial`` are these on one group of one session.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp

from softpeg_jax.trainer.episodes import run_episodes

Trainer = Any  # a softpeg_jax.trainer.train.Trainer (not imported: train imports this module)


def one(tree):
    """``tree`` with a leading batch axis of 1."""
    return jax.tree_util.tree_map(lambda a: a[None], tree)


def unone(tree):
    """``tree`` without its leading batch axis of 1."""
    return jax.tree_util.tree_map(lambda a: a[0], tree)


def _shared_env(trainers: Sequence[Trainer], **per_group):
    """The groups' one env; their trials must also line up (same T and trial counts),
    and every list in ``per_group`` must hold one entry per trainer."""
    if not trainers:
        raise ValueError("no trainers (groups) given")
    for name, items in per_group.items():
        if len(items) != len(trainers):
            raise ValueError(f"{name} has {len(items)} entries for {len(trainers)} trainers (one per group)")
    env = trainers[0].env
    if any(t.env is not env for t in trainers):
        raise ValueError("the trainers of one program must share one PegEnv (make_train(config, env))")
    shape = lambda c: (c.T, c.n_random_trials, c.n_learning_trials)  # noqa: E731
    if any(shape(t.config) != shape(trainers[0].config) for t in trainers):
        raise ValueError("the trainers of one program must have the same T, n_random_trials and "
                         f"n_learning_trials; got {[shape(t.config) for t in trainers]}")
    return env


def init_groups(trainers: Sequence[Trainer], keys, env_params, prevs):
    """New sessions of several groups (e.g. variants) and their random trials.

    Every group's episodes of a random trial run on one batched MJX step
    (:func:`~softpeg_jax.trainer.episodes.run_episodes`). ``Trainer.init`` is this
    on one group of one session.

    Args:
      trainers: one :class:`Trainer` per group (same primitive and protocol,
        one shared env). keys: per group, (B_g, ...) session keys.
      env_params: the env parameters (shared). prevs: per group, the tuple of
        the earlier primitives' batched policies (leading axis B_g).
    Returns:
      per group, ``(Session, TrialMetrics)`` batched over B_g (metrics
      (B_g, n_random_trials, ...)): ``new_session`` → ``n_random_trials`` ×
      (``random_split`` → episode of ``random_group`` → ``finish_random``) →
      ``start_policy``.
    """
    env = _shared_env(trainers, keys=keys, prevs=prevs)
    started = [jax.vmap(t.stages.new_session)(k) for t, k in zip(trainers, keys)]

    def random_trial(sessions, _):
        splits = [jax.vmap(t.stages.random_split)(s) for t, s in zip(trainers, sessions)]
        groups = [t.stages.random_group(sp[1], sp[2], tuple(p)) for t, sp, p in zip(trainers, splits, prevs)]
        episodes = run_episodes(env, env_params, groups)
        out = [jax.vmap(t.stages.finish_random)(s, sp[0], ep[1], ep[2])
               for t, s, sp, ep in zip(trainers, sessions, splits, episodes)]
        return [o[0] for o in out], [o[1] for o in out]

    sessions, metrics = jax.lax.scan(random_trial, [s for s, _ in started], None,
                                     length=trainers[0].config.n_random_trials)
    return [(jax.vmap(t.stages.start_policy)(s, st[1]), jax.tree_util.tree_map(lambda a: jnp.swapaxes(a, 0, 1), m))
            for t, s, st, m in zip(trainers, sessions, started, metrics)]


def learn_groups(trainers: Sequence[Trainer], sessions, env_params, prevs, plan_trial=None):
    """One learning trial of several groups' sessions; every group's episodes on one MJX step.

    ``plan_trial(g, trainer, sessions)`` makes group g's batched
    :class:`TrialPlan` (GP fit + policy optimisation; default
    ``vmap(trainer.stages.plan_trial)``; the sweep passes a chunked, sharded one).
    ``Trainer.learn_trial`` is this on one group of one session.

    Returns per group ``(Session, TrialMetrics)`` batched over the group's sessions.
    """
    _shared_env(trainers, sessions=sessions, prevs=prevs)
    if plan_trial is None:
        plan_trial = lambda g, t, s: jax.vmap(t.stages.plan_trial)(s)  # noqa: E731
    plans = [plan_trial(g, t, s) for g, (t, s) in enumerate(zip(trainers, sessions))]
    return act_groups(trainers, sessions, plans, env_params, prevs)


def act_groups(trainers: Sequence[Trainer], sessions, plans, env_params, prevs):
    """The acting half of a trial: every group's episodes of its batched
    :class:`TrialPlan` on one MJX step, then ``finish_trial``.

    ``learn_groups`` is the plans, then this; the sweep runs the two halves as
    separate programs (:class:`softpeg_jax.pipeline.LearnPipeline`), and its
    random trials through the same one, with ``random_plan``'s plans (what
    :func:`init_groups` does in one program).
    Returns per group ``(Session, TrialMetrics)`` batched over the group's sessions.
    """
    env = _shared_env(trainers, sessions=sessions, plans=plans, prevs=prevs)
    groups = [t.stages.trial_group(p, pr) for t, p, pr in zip(trainers, plans, prevs)]
    episodes = run_episodes(env, env_params, groups)
    return [jax.vmap(t.stages.finish_trial)(s, p, ep[1], ep[2]) for t, s, p, ep in zip(trainers, sessions, plans, episodes)]
