"""Episodes of several session groups in one scan with one MJX step.

A trial's episode — settling at the reset, the earlier learned primitives
(start='sequential') and the primitive itself — is one ``lax.scan`` over
control steps. The MJX step is the most expensive thing in a program to
compile, and XLA compiles it once per call site: a scan per stage, or per
dimensional variant, would compile it again each time. So
:func:`run_episodes` takes any number of *groups* (e.g. the low- and the
full-dim sessions of one primitive, whose policies have different shapes),
computes each group's actions with its own controllers and steps all their
environments with a single batched ``env.step``.

Each group's controllers are picked per step by ``lax.switch`` on the step's
stage index (a static schedule, scanned over), so the groups must share the step schedule (same primitive,
same protocol: :attr:`EpisodePlan.schedule`).
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from softpeg_jax.envs import primitives as P
from softpeg_jax.envs.model import params_batch_shape


class EpisodePlan(NamedTuple):
    """How one session's episode runs (static; built by ``make_train``).

    Attributes:
      stage_of_step: (n_steps,) int32, the stage of each control step: 0
        settling (zero action), 1 + s earlier primitive s, the last this primitive.
      settle_end: (n_steps,) bool, True at the last settling step (velocities
        and step counter are zeroed after it).
      stage_ends: (n_prev,) int, the step after which each earlier primitive ends.
      T: this primitive's control steps (the last T steps).
      start: ``(k_start, k_ep, env_params) -> (EnvState, (k_obs, k_act, k_end))``
        for one session: the start state (unsettled: settling is the first
        steps; already settled where ``env.settle_steps`` is None) and the per-step keys
        (each (n_steps, ...)) for the observation before the step, the
        controller and the observation after it.
      act: ``(stage, obs (6,), key, prev, ctrl_args, final) -> (full action (2,),
        selected action (F,))`` for one session; ``final(obs, key, ctrl_args)``
        is this primitive's controller, ``prev`` the earlier primitives' policies.
      specs: the :class:`~softpeg_jax.envs.primitives.PrimitiveSpec` of each
        primitive stage (the earlier primitives', then this one's): their done
        conditions stop them (``primitives.hold_while_done``).
    """

    stage_of_step: np.ndarray
    settle_end: np.ndarray
    stage_ends: np.ndarray
    T: int
    start: Callable[..., Any]
    act: Callable[..., Any]
    specs: tuple

    @property
    def schedule(self) -> tuple:
        """What groups run together must share."""
        return (tuple(self.stage_of_step), tuple(self.settle_end), self.T, tuple(self.specs))

    def done(self, stage, obs):
        """The done condition of the stage's primitive on obs (..., 6) -> bool (...);
        False while settling (stage 0)."""
        flags = jnp.stack([jnp.zeros(obs.shape[:-1], bool)] + [P.done(sp, obs) for sp in self.specs], axis=-1)
        return jnp.take(flags, stage, axis=-1)


class EpisodeGroup(NamedTuple):
    """B sessions sharing an :class:`EpisodePlan` and a final controller.

    ``k_start``, ``k_ep`` (B, ...) keys; ``prev`` a tuple of batched (B, ...)
    policy pytrees; ``ctrl_args`` a batched pytree passed to ``final`` (or ``None``).
    """

    plan: EpisodePlan
    final: Callable[..., Any]
    k_start: jax.Array
    k_ep: jax.Array
    prev: tuple
    ctrl_args: Any


def _concat(trees):
    return jax.tree_util.tree_map(lambda *a: jnp.concatenate(a, axis=0), *trees)


def run_episodes(env, env_params, groups: Sequence[EpisodeGroup], with_steps: bool = False):
    """Run every group's episodes in one scan (one batched ``env.step`` per step).

    Every primitive stage stops when its job is done: at each of its steps
    before which its done condition holds on the noise-free state, its command
    (the full and the selected action) is zero
    (:func:`softpeg_jax.envs.primitives.hold_while_done`), and the selected
    actions returned are the ones applied.

    Returns, per group, ``(final EnvState (B, ...), obs (B, T+1, 6), actions
    (B, T, F), ends (B, n_prev, 6))``: this primitive's observations (the last
    one after its final step) and selected actions, and the observation at
    the end of each earlier primitive. With ``with_steps`` each tuple has a
    fifth entry ``(before, after)``, both (B, n_steps, 6): the observation
    before and after every control step of the whole episode (settling and
    earlier primitives included; ``plan.stage_of_step`` says whose step it is).

    ``env_params`` is one PegParams set, shared by every episode, or one set
    per session: leaves with a leading axis B equal to every group's size,
    session i of each group running set i (:func:`episode_params`).
    """
    plan0 = groups[0].plan
    for g in groups[1:]:
        if g.plan.schedule != plan0.schedule:
            raise ValueError("run_episodes: groups must share the step schedule (same primitive and protocol)")
    sizes = [int(g.k_start.shape[0]) for g in groups]
    offsets = np.cumsum([0] + sizes)
    all_params, ax = episode_params(env_params, sizes)
    starts = [jax.vmap(g.plan.start, in_axes=(0, 0, ax))(g.k_start, g.k_ep, env_params) for g in groups]
    state = _concat([s for s, _ in starts])
    k_obs, k_act, k_end = (jnp.swapaxes(k, 0, 1) for k in _concat([ks for _, ks in starts]))
    env_params = all_params
    observe = jax.vmap(env.observe, in_axes=(0, ax, 0))
    observe_clean = jax.vmap(env.observe, in_axes=(0, ax))

    def body(state, xs):
        stage, last_settle, ko, ka, ke = xs
        obs = observe(state, env_params, ko)
        done_now = plan0.done(stage, observe_clean(state, env_params))
        fulls, sels = [], []
        for g, lo, hi in zip(groups, offsets[:-1], offsets[1:]):
            act = lambda o, k, pr, c, g=g: g.plan.act(stage, o, k, pr, c, g.final)  # noqa: E731
            full, sel = jax.vmap(act)(obs[lo:hi], ka[lo:hi], tuple(g.prev), g.ctrl_args)
            fulls.append(P.hold_while_done(done_now[lo:hi], full)[1])
            sels.append(P.hold_while_done(done_now[lo:hi], sel)[1])
        state = jax.vmap(env.step, in_axes=(0, 0, ax))(state, jnp.concatenate(fulls), env_params)
        state = jax.vmap(env.end_settle, in_axes=(0, None))(state, last_settle)
        return state, (obs, tuple(sels), observe(state, env_params, ke))

    xs = (jnp.asarray(plan0.stage_of_step), jnp.asarray(plan0.settle_end), k_obs, k_act, k_end)
    state, (obs, sels, after) = jax.lax.scan(body, state, xs)
    obs, after = jnp.swapaxes(obs, 0, 1), jnp.swapaxes(after, 0, 1)  # (B_all, n_steps, 6)
    T = plan0.T
    out = []
    for i, (lo, hi) in enumerate(zip(offsets[:-1], offsets[1:])):
        st = jax.tree_util.tree_map(lambda a: a[lo:hi], state)
        o = jnp.concatenate([obs[lo:hi, -T:], after[lo:hi, -1:]], axis=1)
        out.append((st, o, jnp.swapaxes(sels[i], 0, 1)[:, -T:], after[lo:hi][:, plan0.stage_ends])
                   + (((obs[lo:hi], after[lo:hi]),) if with_steps else ()))
    return out


def episode_params(env_params, sizes: Sequence[int]):
    """:func:`run_episodes`' parameters for all the groups' episodes together, and
    their vmap axis (a group's own episodes take ``env_params`` as given). One shared
    set: itself, axis None. One set per session (leading axis B): the B sets
    repeated for every group (concatenated as the groups' episodes are), axis 0;
    ValueError unless every group has B sessions."""
    batch = params_batch_shape(env_params)
    if batch == ():
        return env_params, None
    if len(batch) != 1 or any(n != batch[0] for n in sizes):
        raise ValueError(f"run_episodes: per-session env_params of batch shape {batch} for groups of "
                         f"{list(sizes)} sessions (each group needs one set per session)")
    return _concat([env_params] * len(sizes)), 0


def left_operating_range(plan: EpisodePlan, specs: Sequence, before, after):
    """Per stage of the episode, whether it ever met its primitive's error condition.

    Stage s (``specs[s]``: the earlier primitives', then this one's
    :class:`~softpeg_jax.envs.primitives.PrimitiveSpec`) errs if the
    observation before any of its control steps (its start included), or the
    one after its last, is outside the spec's operating box (or not finite):
    the observations its controller saw, as the robot's skill runner checks
    them (:func:`softpeg_jax.robot.rollout.run_primitive`; the simulated
    :func:`~softpeg_jax.envs.skill_graph.run_skill_graph` checks the state
    after every step).

    Args:
      plan: the episodes' plan. specs: one spec per primitive stage
        (``len(plan.stage_ends) + 1``). before, after: (..., n_steps, 6) from
        :func:`run_episodes` ``with_steps``.
    Returns:
      (..., len(specs)) bool.
    """
    if len(specs) != len(plan.stage_ends) + 1:
        raise ValueError(f"left_operating_range: {len(specs)} specs for an episode of "
                         f"{len(plan.stage_ends) + 1} primitive stages")
    flags = []
    for s, spec in enumerate(specs):
        steps = np.flatnonzero(np.asarray(plan.stage_of_step) == 1 + s)
        flags.append(jnp.any(P.error(spec, before[..., steps, :]), axis=-1)
                     | P.error(spec, after[..., steps[-1], :]))
    return jnp.stack(flags, axis=-1)


def _key_chain(key, n: int, parts: int):
    """(n, ...) keys: n times ``key, *sub = split(key, parts)``; returns (sub..., last key)."""
    def body(k, _):
        ks = jax.random.split(k, parts)
        return ks[0], tuple(ks[1:])
    last, subs = jax.lax.scan(body, key, None, length=n)
    return subs, last


def _episode_keys(n_settle: int, stage_T: tuple, T: int, k_start, k_ep):
    """(reset key, per-step observation / action / end-of-step observation keys, each
    (n_settle + sum(stage_T) + T, ...)) of one episode, derived as a per-stage loop would."""
    if stage_T:
        k_reset, key = jax.random.split(k_start)
    else:
        k_reset, key = k_start, None
    filler = lambda n: jnp.broadcast_to(k_reset, (n,) + k_reset.shape)  # noqa: E731 (unused keys)
    k_obs, k_act, k_end = [filler(n_settle)], [filler(n_settle)], [filler(n_settle)]
    for t in stage_T:
        key, k_stage = jax.random.split(key)
        (obs_keys,), _ = _key_chain(k_stage, t, 2)
        k_obs.append(obs_keys)
        k_act.append(filler(t))
        k_end.append(jnp.concatenate([filler(t - 1), jax.random.fold_in(k_stage, 1)[None]]))
    (obs_keys, act_keys), last = _key_chain(k_ep, T, 3)
    k_obs.append(obs_keys)
    k_act.append(act_keys)
    k_end.append(jnp.concatenate([filler(T - 1), jax.random.fold_in(last, 1)[None]]))
    return k_reset, tuple(jnp.concatenate(k) for k in (k_obs, k_act, k_end))


def _episode_start(env, reset_to: str, n_settle: int, stage_T: tuple, T: int, k_start, k_ep, env_params):
    """:attr:`EpisodePlan.start` of :func:`chain_episode`: the start state (placed, to be
    settled by the first ``n_settle`` steps; or, with none, settled by ``env.reset_to``) and the keys."""
    k_reset, keys = _episode_keys(n_settle, stage_T, T, k_start, k_ep)
    if n_settle:
        return env.place_to(k_reset, env_params, reset_to), keys
    return env.reset_to(k_reset, env_params, reset_to), keys


def _episode_act(stage_ctrls: tuple, zero_sel, dtype, stage, obs, k, prev, ctrl_args, final):
    """:attr:`EpisodePlan.act` of :func:`chain_episode`: the controller of the step's stage
    (settling: zero; an earlier primitive s: ``stage_ctrls[s](obs, prev[s])``, selected
    action ``zero_sel`` (F,); this primitive: ``final(obs, k, ctrl_args)``)."""
    branches = [lambda: (jnp.zeros((2,), dtype), zero_sel)]  # settling: arm still
    for s, ctrl in enumerate(stage_ctrls):
        branches.append(lambda s=s, ctrl=ctrl: (ctrl(obs, prev[s]), zero_sel))
    branches.append(lambda: final(obs, k, ctrl_args))
    return jax.lax.switch(stage, branches)


def chain_episode(env, T: int, F: int, stage_ctrls: Sequence[Callable], stage_T: Sequence[int], reset_to: str,
                  dtype, specs: Sequence) -> EpisodePlan:
    """The :class:`EpisodePlan` of a training episode: settle at the reset, run the
    earlier primitives' learned policies (the sequential protocol), then T steps of
    the primitive in training.

    A trial's whole episode is one ``lax.scan`` with one ``env.step`` in its
    body (the MJX step is the program's most expensive thing to compile; a
    scan per stage would compile it once per stage). Each step's controller is
    picked by ``lax.switch`` on the step's stage index (a static schedule,
    scanned); every PRNG key is derived exactly as a per-stage loop would
    (:func:`_episode_keys`).

    Args:
      env: the PegEnv. T: the primitive's horizon. F: its action dims.
      stage_ctrls: per earlier primitive, ``(obs (6,), policy) -> full action (2,)``.
      stage_T: their horizons. reset_to: the primitive whose start the episode
        resets to (the first of the chain). dtype: the computation's float dtype.
      specs: the specs of the earlier primitives, then this one's (len(stage_T) + 1).
    """
    specs, stage_T = tuple(specs), tuple(stage_T)
    if len(specs) != len(stage_T) + 1:
        raise ValueError(f"chain_episode: {len(specs)} specs for {len(stage_T) + 1} primitive stages")
    n_settle = env.settle_steps or 0  # None: settle with env.reset_to (a second physics site)
    n_steps = n_settle + sum(stage_T) + T
    # per step: 0 settling, 1 + s earlier primitive s, 1 + len(prev) this primitive
    stage_of_step = np.concatenate([np.zeros(n_settle, np.int32)]
                                   + [np.full(t, 1 + s, np.int32) for s, t in enumerate(stage_T)]
                                   + [np.full(T, 1 + len(stage_T), np.int32)])
    settle_end = np.zeros(n_steps, bool)
    if n_settle:
        settle_end[n_settle - 1] = True
    # the step after which each earlier primitive ends (its observation is kept)
    stage_ends = np.cumsum((n_settle,) + stage_T)[1:] - 1
    start = functools.partial(_episode_start, env, reset_to, n_settle, stage_T, T)
    act = functools.partial(_episode_act, tuple(stage_ctrls), jnp.zeros((F,), dtype), dtype)
    return EpisodePlan(stage_of_step, settle_end, stage_ends, T, start, act, specs)
