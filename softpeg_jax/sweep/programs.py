"""The jitted programs of one primitive's sweep: every variant's sessions at once."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax.sharding import NamedSharding, PartitionSpec

from softpeg_jax import distributed as dist
from softpeg_jax.envs import PRIMITIVES, make_peg_env
from softpeg_jax.trainer.episodes import left_operating_range, run_episodes
from softpeg_jax.names import LEARNED
from softpeg_jax.trainer.train import act_groups, make_train
from softpeg_jax.pipeline import LearnPipeline
from softpeg_jax.sweep.design import tile_cells
from softpeg_jax.sweep_config import SweepConfig, row_buckets


# --------------------------------------------------------------------------- programs


class PrimitivePrograms:
    """Jitted programs training every variant of one primitive at once.

    ``init(keys, env_params, prev)`` and ``learn(sessions, env_params, prev)``
    take dicts variant -> batched (leading axis = sessions) pytrees and return
    dicts of the same. ``learn`` is a
    :class:`~softpeg_jax.pipeline.LearnPipeline` of 2·V + 1 programs: per
    variant the GP fit and the policy optimisation (each one ``vmap`` over
    the sessions), then ``act``, every variant's episodes on one batched MJX
    step (:func:`~softpeg_jax.trainer.episodes.run_episodes`); with
    ``row_buckets`` > 1 also the GP fit and policy optimisation of each row
    bucket (``learn.buckets``: their row counts; ``learn(..., rows=done * horizon)``
    picks them). ``init`` runs the
    random trials through that same ``act`` program (with random plans),
    between two small programs (``start``: new sessions; ``begin``: the
    initial policies), so the MJX step is compiled once per primitive.

    With a ``mesh`` (see :mod:`softpeg_jax.distributed`) every program is a
    ``shard_map`` over the mesh's session axis: inputs must be global arrays
    whose session axis is a multiple of the mesh size (``SessionLayout.put``)
    and env_params replicated, or, with ``per_session_params`` (default: the
    sweep has a design grid), one PegParams set per session (leaves (sessions,
    ...), laid out like the sessions: every variant's session i runs set i).
    ``session_chunk`` runs each device's sessions'
    learning that many at a time (``lax.map``; the episodes, whose memory is
    small, always run on all of them together); ``remat`` rematerialises the
    rollout in the policy gradient. Neither changes the results.
    """

    def __init__(self, sweep: SweepConfig, primitive: str, env=None, *, mesh=None,
                 session_chunk: int | None = None, remat: bool = False, per_session_params: bool | None = None):
        self.mesh, self.session_chunk, self.remat = mesh, session_chunk, remat
        self.per_session_params = sweep.per_session_params if per_session_params is None else bool(per_session_params)
        env_arg = lambda i: () if self.per_session_params else (i,)  # noqa: E731 (env_params: sharded, or replicated)

        def tcfg(v):
            c = sweep.train_config(primitive, v)
            return dataclasses.replace(c, opt=dataclasses.replace(c.opt, remat=True)) if remat else c

        if env is None:
            env = sweep_env(sweep)
        self.trainers = {v: make_train(tcfg(v), env) for v in sweep.variants}
        per = lambda f, axes: dist.batch_sessions(f, axes, session_chunk)  # noqa: E731

        trainers = list(self.trainers.values())
        names = list(self.trainers)

        self.n_random_trials = sweep.n_random_trials

        def start(keys):
            return {v: jax.vmap(t.stages.new_session)(keys[v]) for v, t in self.trainers.items()}

        def random_plans(sessions):
            return {v: jax.vmap(t.stages.random_plan)(sessions[v]) for v, t in self.trainers.items()}

        def begin(sessions, policy_keys, trials):
            return {v: (jax.vmap(t.stages.start_policy)(sessions[v], policy_keys[v]),
                        jax.tree_util.tree_map(lambda *a: jnp.stack(a, axis=1), *[m[v] for m in trials]))
                    for v, t in self.trainers.items()}

        def act(sessions, plans, env_params, prev):
            out = act_groups(trainers, [sessions[v] for v in names], [plans[v] for v in names], env_params,
                             [prev[v] for v in names])
            return dict(zip(names, out))

        # the specs of the evaluation episode's primitive stages: the earlier ones, then this one
        self.chain = tuple(PRIMITIVES[p] for p in sweep.train_config(primitive, sweep.variants[0])
                           .previous_primitives()) + (PRIMITIVES[primitive],)

        evaluate = functools.partial(evaluation_runs, self.trainers, env, self.chain, self.per_session_params)

        # the random trials: new sessions, then each trial through the learn pipeline's
        # act stage with random plans, then the initial policies (see init)
        self.start = dist.shard_sessions(start, mesh, (), n_args=1)
        self.random_plans = dist.shard_sessions(random_plans, mesh, (), n_args=1)
        self.begin = dist.shard_sessions(begin, mesh, (), n_args=3)
        # the learning trial: per variant GP fit and policy optimisation (chunked: the
        # memory is there), then the joint episodes; separate programs (see pipeline)
        stages = {"act": dist.shard_sessions(act, mesh, replicated_args=env_arg(2), n_args=4)}
        first = sweep.train_config(primitive, sweep.variants[0])
        self.horizon = first.T
        buckets = row_buckets(first.capacity, sweep.row_buckets)  # then self.learn.buckets
        for v, t in self.trainers.items():
            stages[f"gp:{v}"] = dist.shard_sessions(per(t.stages.fit_dynamics, (0,)), mesh, (), n_args=1)
            stages[f"policy:{v}"] = dist.shard_sessions(per(t.stages.plan_from_model, (0, 0)), mesh, (), n_args=2)
            for r in buckets:  # the first r rows: a GP of r points, and the same optimisation against it
                fit_rows = functools.partial(t.stages.fit_dynamics, rows=r)
                stages[f"gp:{v}@{r}"] = dist.shard_sessions(per(fit_rows, (0,)), mesh, (), n_args=1)
                stages[f"policy:{v}@{r}"] = stages[f"policy:{v}"]  # one jit; a program per GP shape
        self.learn = LearnPipeline(
            names, stages, None if mesh is None else NamedSharding(mesh, PartitionSpec(dist.AXIS)))
        self.evaluate = dist.shard_sessions(evaluate, mesh, replicated_args=env_arg(1), n_args=4)

    def init(self, keys, env_params, prev, act=None) -> dict:
        """New sessions and their random trials -> {variant: (Session, TrialMetrics
        (sessions, n_random_trials, ...))}: :func:`~softpeg_jax.trainer.train.init_groups`
        as small programs around ``act`` (default: ``learn.stages["act"]``; the
        sweep passes the background-compiled one), so that the MJX step is compiled
        once for the random and the learning trials. Arguments as ``learn``'s,
        with ``keys`` ({variant: (sessions, ...) session keys}) for the sessions.
        """
        act = self.learn.stages["act"] if act is None else act
        started = self.start(keys)
        sessions = {v: s for v, (s, _) in started.items()}
        trials = []
        for _ in range(self.n_random_trials):
            out = act(sessions, self.random_plans(sessions), env_params, prev)
            sessions = {v: o[0] for v, o in out.items()}
            trials.append({v: o[1] for v, o in out.items()})
        return self.begin(sessions, {v: k for v, (_, k) in started.items()}, tuple(trials))

    def session_shapes(self, keys: dict) -> dict:
        """Abstract (shape, dtype) batched Sessions of ``init(keys, ...)``, per variant.

        They are those of ``new_session``: the random trials and ``start_policy``
        change no shape or dtype. Tracing only ``new_session`` spares the random
        trials' MJX episodes a second trace (seconds, on the critical path of the
        background compilation).
        """
        return {v: jax.eval_shape(jax.vmap(t.stages.new_session), keys[v])[0] for v, t in self.trainers.items()}

    def plan_shapes(self, sessions: dict) -> dict:
        """Abstract batched :class:`~softpeg_jax.trainer.train.TrialPlan` of the
        ``policy:v`` stages for these (abstract) sessions, per variant, without
        tracing the optimisation (those of ``Trainer.stages.random_plan``, the same): with
        them the ``act`` stage is lowered first (:meth:`LearnPipeline.lower_stages`)."""
        return {v: jax.eval_shape(jax.vmap(t.stages.random_plan), sessions[v]) for v, t in self.trainers.items()}


def evaluation_runs(trainers: dict, env, chain: tuple, per_session_params: bool, policies, env_params, keys,
                    prev) -> dict:
    """:attr:`PrimitivePrograms.evaluate` (before its ``jit``): ``{variant: (ends (S, R,
    stages, 6), left (S, R, stages) bool)}``, the observation at the end of each
    primitive of ``chain`` and whether it ever left its operating range
    (:func:`~softpeg_jax.trainer.episodes.left_operating_range`), of R runs per
    session (``keys`` {variant: (S, R, ...)}). Every variant's sessions x runs on one
    MJX step (Trainer.runs.run_chain's key use); with ``per_session_params`` each
    session's parameter set for its R runs."""
    groups, shapes = [], []
    for v, t in trainers.items():
        S, R = keys[v].shape[:2]
        k_start, k_ep = jax.vmap(jax.random.split, out_axes=1)(keys[v].reshape((S * R,) + keys[v].shape[2:]))
        rep = lambda tree: jax.tree_util.tree_map(lambda a: jnp.repeat(a, R, axis=0), tree)  # noqa: E731
        groups.append(t.runs.episode_group(k_start, k_ep, rep(tuple(prev[v])), rep(policies[v])))
        shapes.append((S, R))
    params = rep(env_params) if per_session_params else env_params  # every variant's S are alike
    out = {}
    for g, v, (S, R), (_, obs, _, ends, steps) in zip(
            groups, trainers, shapes, run_episodes(env, params, groups, with_steps=True)):
        left = left_operating_range(g.plan, chain, *steps)
        out[v] = (jnp.concatenate([ends, obs[:, -1:]], axis=1).reshape(S, R, -1, 6), left.reshape(S, R, -1))
    return out


def primitive_programs(config: SweepConfig, primitive: str, mesh=None, session_chunk=None,
                       remat: bool = False) -> PrimitivePrograms:
    """Cached :class:`PrimitivePrograms` (a resumed or repeated sweep reuses compilations,
    also one that differs only in the settings the programs do not depend on:
    ``seed``, ``eval_runs``, ``checkpoint_every``, which are inputs or host-side,
    and the design grid's values: only whether there is one, which makes the
    env parameters per session, shapes the programs)."""
    key = dataclasses.replace(config, seeds=tuple(range(len(config.seeds))), eval_runs=1, checkpoint_every=1,
                              graph_runs=1, graph_retries=0, design=())
    return _cached_programs(key, primitive, mesh, session_chunk, remat, config.per_session_params)


@functools.lru_cache(maxsize=16)
def _cached_programs(config: SweepConfig, primitive: str, mesh, session_chunk, remat: bool,
                     per_session_params: bool = False) -> PrimitivePrograms:
    return PrimitivePrograms(config, primitive, sweep_env(config), mesh=mesh, session_chunk=session_chunk,
                             remat=remat, per_session_params=per_session_params)


def sweep_env(config: SweepConfig):
    """The MJX model the sweep's episodes run in (one per control rate and process,
    so that every program of the sweep shares its compiled physics)."""
    return _peg_env(config.train.env)


@functools.lru_cache(maxsize=4)
def _peg_env(peg_config):
    return make_peg_env(peg_config)


def session_keys(config: SweepConfig, primitive_index: int) -> dict[str, jax.Array]:
    """variant -> (n_sessions, ...) keys of primitive ``primitive_index``'s sessions: for
    each master seed in turn, ``n_seeds`` keys from the seed, the primitive's index and
    the variant's index in ``config.variants``; with a design grid, the same
    keys for every cell (:func:`~softpeg_jax.sweep.design.tile_cells`)."""
    def of_seed(seed):
        base = jax.random.fold_in(jax.random.PRNGKey(seed), primitive_index)
        return {v: jax.random.split(jax.random.fold_in(base, i), config.n_seeds)
                for i, v in enumerate(config.variants)}

    per_seed = [of_seed(s) for s in config.seeds]
    if len(per_seed) == 1:
        return tile_cells(config, per_seed[0])
    return tile_cells(config, {v: jnp.concatenate([k[v] for k in per_seed]) for v in config.variants})



def programs_for(config, primitive, parallel, mesh, layout, env_params_in, prev_in):
    """The primitive's programs under ``parallel``, resolving ``session_chunk='auto'``."""
    if parallel is None:
        return primitive_programs(config, primitive)

    chunk = parallel.session_chunk
    if chunk == "auto" and dist.memory_limit(mesh.local_devices[0]) is None:
        # The backend reports no limit (CPU): no chunking, except with several local CPU
        # devices and several sessions each, where concurrent batched LAPACK calls
        # (jaxlib's ParallelBatchMap) deadlock XLA:CPU's shared pool: one session at a time.
        several = len(mesh.local_devices) > 1 and layout.n_pad // mesh.size > 1
        chunk = 1 if several and mesh.local_devices[0].platform == "cpu" else None
    if chunk == "auto":

        probe = primitive_programs(config, primitive, mesh, None, parallel.remat)
        keys = layout.put(session_keys(config, 0))
        sess = jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=layout.sharding),
                                      probe.session_shapes(keys))
        chunk = dist.auto_session_chunk(probe.learn, (sess, env_params_in, prev_in),
                                        layout.n_pad // mesh.size)
    return primitive_programs(config, primitive, mesh, chunk, parallel.remat)



def previous_policies(config: SweepConfig, primitive: str, policies: dict) -> dict[str, tuple]:
    if config.protocol != "sequential":
        return {v: () for v in config.variants}
    earlier = LEARNED[: LEARNED.index(primitive)]
    return {v: tuple(policies[p][v] for p in earlier) for v in config.variants}

