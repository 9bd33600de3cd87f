"""A learning trial of every variant as a pipeline of separately compiled programs.

The sweep's learning trial (``PrimitivePrograms.learn``) is, per variant v,

* ``gp:v``     ``(sessions[v]) -> GPModel``: the GP dynamics fit;
* ``policy:v`` ``(sessions[v], gp) -> TrialPlan``: the policy optimisation;

then one

* ``act``      ``(sessions, plans, env_params, prev) -> {v: (Session, TrialMetrics)}``:
  every variant's episodes on one batched MJX step and the bookkeeping
  (:func:`~softpeg_jax.trainer.train.act_groups`).

Each stage is its own ``jit``. The arithmetic is that of one fused program
(:func:`~softpeg_jax.trainer.train.learn_groups`), but 2·V + 1 smaller XLA
programs compile side by side in a thread pool (XLA compiles without the
GIL), so the wall time of compilation is about that of the largest stage
rather than the sum (docs/benchmarks.md). The GP models and plans
between stages stay on the device (no host round trip), and each stage is
dispatched asynchronously, so the device runs the stages back to back.

The buffer of a session fills from the front, T rows a trial, at a fixed
capacity. A pipeline may also hold *row buckets*: for a row count r below
the capacity, stages ``gp:v@r`` (the GP fit on the buffer's first r rows)
and ``policy:v@r`` (the same optimisation against that smaller GP). Called
with ``rows`` (the rows filled so far), the pipeline runs the stages of the
smallest bucket that holds them, else the full-capacity ones: the same
trial, to rounding, at a cost that follows the data instead of the capacity.

Given the plans' shapes, ``act`` is lowered first, so that its compilation
(it holds the MJX step, one of the slowest to compile) starts while the
planning stages are still being traced.

A :class:`LearnPipeline` holds one callable per stage: jitted functions
(:meth:`LearnPipeline.lower` lowers them), ``jax.stages.Lowered`` objects
(:meth:`LearnPipeline.compile`) or compiled executables; a pipeline of
compiled stages is called like the jitted one.
"""

from __future__ import annotations

from typing import Any, Callable, Iterator, Mapping, NamedTuple, Sequence

import jax

__all__ = ["LearnPipeline", "MemoryEstimate", "stage_names", "stage_parts"]


def stage_names(variants: Sequence[str], act_first: bool = False, buckets: Sequence[int] = ()) -> tuple[str, ...]:
    """The stages in lowering order: ``gp:v, policy:v`` per variant (the full
    variants first: they take longest to compile), the row buckets' (``gp:v@r,
    policy:v@r``, smallest r first: the first trials use them) before the
    full-capacity ones, then ``act``; with ``act_first``, ``act`` (given the
    plans' shapes, see :meth:`LearnPipeline.lower_stages`) before them."""
    ordered = sorted(variants, key=lambda v: not v.startswith("full"))
    suffixes = [f"@{r}" for r in sorted(buckets)] + [""]
    planning = tuple(s for x in suffixes for v in ordered for s in (f"gp:{v}{x}", f"policy:{v}{x}"))
    return ("act",) + planning if act_first else planning + ("act",)


def stage_parts(name: str) -> tuple[str, str, str]:
    """(kind, variant, bucket suffix) of a stage name: ``"policy:full@96"`` ->
    ``("policy", "full", "@96")``, ``"gp:low"`` -> ``("gp", "low", "")``, ``"act"`` -> ``("act", "", "")``."""
    kind, _, rest = name.partition(":")
    v, at, r = rest.partition("@")
    return kind, v, at + r


def _shapes(tree) -> tuple:
    """(tree structure, [(shape, dtype) per leaf]) of a pytree of arrays or abstract arrays."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return treedef, [(tuple(a.shape), str(a.dtype)) for a in leaves]


class MemoryEstimate(NamedTuple):
    """``memory_analysis()``-like fields (bytes) of a whole pipeline, for
    :func:`softpeg_jax.distributed.auto_session_chunk`: each the largest over
    the stages (``act``'s arguments hold every variant's sessions and plans,
    the buffers alive between stages)."""

    argument_size_in_bytes: int
    output_size_in_bytes: int
    temp_size_in_bytes: int


class LearnPipeline:
    """``learn(sessions, env_params, prev) -> {variant: (Session, TrialMetrics)}`` as stages.

    Args:
      variants: the variant names, in the order of the output dict.
      stages: stage name (:func:`stage_names`) -> callable (jitted, lowered or
        compiled); the row buckets are those of the ``gp:v@r`` names.
      sharding: the sharding of every stage output's leading session axis
        (``None`` on one device); attached to the abstract intermediate
        arguments when lowering.
    """

    def __init__(self, variants: Sequence[str], stages: Mapping[str, Any], sharding=None):
        self.variants = tuple(variants)
        self.buckets = tuple(sorted({int(stage_parts(n)[2][1:]) for n in stages if stage_parts(n)[2]}))
        missing = set(stage_names(self.variants, buckets=self.buckets)) - set(stages)
        if missing:
            raise ValueError(f"LearnPipeline: missing stages {sorted(missing)}")
        self.stages = dict(stages)
        self.sharding = sharding

    def suffix(self, rows: int | None) -> str:
        """The stage-name suffix for a buffer with ``rows`` rows filled: ``"@r"`` of
        the smallest bucket ``r >= rows``, ``""`` (full capacity) if none or ``rows`` is None."""
        fits = [r for r in self.buckets if rows is not None and r >= rows]
        return f"@{fits[0]}" if fits else ""

    def __call__(self, sessions, env_params, prev, rows: int | None = None):
        """One learning trial; ``rows``: the rows filled in every session's buffer
        (the planning stages of :meth:`suffix`'s bucket run; default: full capacity)."""
        st, x = self.stages, self.suffix(rows)
        plans = {v: st[f"policy:{v}{x}"](sessions[v], st[f"gp:{v}{x}"](sessions[v])) for v in self.variants}
        return st["act"](sessions, plans, env_params, prev)

    def _abstract(self, tree) -> Any:
        """Abstract arguments for a stage: ``tree``'s shapes and dtypes (e.g. a lowered
        stage's ``out_info``) on the stage outputs' sharding."""
        return jax.tree_util.tree_map(
            lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=self.sharding), tree)

    def lower_stages(self, sessions, env_params, prev, plan_shapes=None) -> Iterator[tuple[str, Any]]:
        """Lower the (jitted) stages one at a time, in :func:`stage_names` order;
        yields ``(name, jax.stages.Lowered)``. Arguments concrete or abstract
        (``jax.ShapeDtypeStruct`` with the input shardings).

        ``plan_shapes`` (variant -> the shapes and dtypes of ``policy:v``'s
        output, e.g. from ``jax.eval_shape`` of something cheaper than the
        optimisation) lowers ``act`` first, so that its compilation (the MJX
        step: one of the slowest) starts before the planning stages are traced; each
        ``policy:v`` is then checked against them (``ValueError`` if they differ).
        """
        gp, plans = {}, {}
        if plan_shapes is not None:
            plan_shapes = {v: self._abstract(plan_shapes[v]) for v in self.variants}
        for name in stage_names(self.variants, act_first=plan_shapes is not None, buckets=self.buckets):
            kind, v, x = stage_parts(name)
            fn = self.stages[name]
            if kind == "gp":
                lowered = fn.lower(sessions[v])
                gp[v, x] = self._abstract(lowered.out_info)
            elif kind == "policy":
                lowered = fn.lower(sessions[v], gp[v, x])
                plan = self._abstract(lowered.out_info)
                first = plans.setdefault(v, plan)  # every bucket's plans: the same shapes (act takes any)
                if _shapes(plan) != _shapes(first):
                    raise ValueError(f"LearnPipeline: stage {name} returns {_shapes(plan)}, "
                                     f"unlike the other buckets' policy:{v} ({_shapes(first)})")
                if plan_shapes is not None and _shapes(plan) != _shapes(plan_shapes[v]):
                    raise ValueError(f"LearnPipeline: stage {name} returns {_shapes(plan)}, "
                                     f"but act was lowered for plans {_shapes(plan_shapes[v])}")
            else:
                act_plans = {v: plans[v] for v in self.variants} if plan_shapes is None else plan_shapes
                lowered = fn.lower(sessions, act_plans, env_params, prev)
            yield name, lowered

    def lower(self, sessions, env_params, prev, plan_shapes=None) -> "LearnPipeline":
        """The pipeline of ``jax.stages.Lowered`` stages for these arguments."""
        return LearnPipeline(self.variants, dict(self.lower_stages(sessions, env_params, prev, plan_shapes)),
                             self.sharding)

    def compile(self, pool=None) -> "LearnPipeline":
        """Compile lowered stages (side by side in ``pool``, a
        ``concurrent.futures.Executor``, if given) -> pipeline of executables."""
        if pool is None:
            return self.map_stages(lambda name, s: s.compile())
        futures = {name: pool.submit(s.compile) for name, s in self.stages.items()}
        return LearnPipeline(self.variants, {n: f.result() for n, f in futures.items()}, self.sharding)

    def map_stages(self, f: Callable[[str, Any], Any]) -> "LearnPipeline":
        """The pipeline with every stage ``s`` replaced by ``f(name, s)``."""
        return LearnPipeline(self.variants, {n: f(n, s) for n, s in self.stages.items()}, self.sharding)

    def memory_analysis(self) -> MemoryEstimate | None:
        """Compiled stages: per field, the largest over the stages (they run one
        after the other; taking each maximum separately errs on the large side);
        ``None`` if a backend reports none."""
        rows = []
        for s in self.stages.values():
            ma = s.memory_analysis()
            if ma is None:
                return None
            rows.append((int(ma.argument_size_in_bytes), int(ma.output_size_in_bytes),
                         int(ma.temp_size_in_bytes)))
        return MemoryEstimate(*(max(col) for col in zip(*rows)))
