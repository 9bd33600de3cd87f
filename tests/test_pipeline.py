"""LearnPipeline: stages lowered in order, compiled side by side, called like the jits.

Toy stages (small jitted functions of the same signatures as the sweep's), so
this is quick; the sweep's own pipeline is checked in test_train_sweep.py.
"""

from __future__ import annotations

import concurrent.futures

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softpeg_jax.pipeline import LearnPipeline, stage_names

VARIANTS = ("low", "full")


def _toy_pipeline():
    def gp(v):
        return jax.jit(lambda s: {"w": s["x"] * (2.0 if v == "low" else 3.0)})

    def policy(s, model):
        return {"p": jnp.sum(model["w"] * s["x"], axis=-1), "k": s["x"][:, 0]}

    def act(sessions, plans, env_params, prev):
        return {v: (sessions[v]["x"] + plans[v]["p"][:, None] * env_params, plans[v]["k"] + prev[v])
                for v in sessions}

    stages = {"act": jax.jit(act)}
    for v in VARIANTS:
        stages[f"gp:{v}"] = gp(v)
        stages[f"policy:{v}"] = jax.jit(policy)
    return LearnPipeline(VARIANTS, stages)


def _args():
    sessions = {"low": {"x": jnp.arange(6.0).reshape(3, 2)}, "full": {"x": jnp.arange(12.0).reshape(3, 4)}}
    return sessions, jnp.asarray(0.5), {v: jnp.ones(3) for v in VARIANTS}


def test_stage_order_puts_full_variants_first_and_act_last():
    assert stage_names(("low", "full")) == ("gp:full", "policy:full", "gp:low", "policy:low", "act")
    assert stage_names(("low",)) == ("gp:low", "policy:low", "act")


def test_pipeline_lowers_compiles_in_a_pool_and_matches_the_jits():
    pipe = _toy_pipeline()
    sessions, env_params, prev = _args()
    expected = pipe(sessions, env_params, prev)
    abstract = jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), (sessions, env_params, prev))
    names = [name for name, _ in pipe.lower_stages(*abstract)]
    assert names == list(stage_names(VARIANTS))
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        compiled = pipe.lower(*abstract).compile(pool)
    for a, b in zip(jax.tree_util.tree_leaves(compiled(sessions, env_params, prev)),
                    jax.tree_util.tree_leaves(expected)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # hand-checked values: low p = sum(2 x * x), full p = sum(3 x * x)
    x = np.arange(6.0).reshape(3, 2)
    np.testing.assert_allclose(np.asarray(expected["low"][0]), x + 0.5 * (2 * x * x).sum(1)[:, None])
    # sequential compilation gives the same results
    seq = pipe.lower(sessions, env_params, prev).compile()
    for a, b in zip(jax.tree_util.tree_leaves(seq(sessions, env_params, prev)),
                    jax.tree_util.tree_leaves(expected)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # memory: per field the largest stage; act's arguments hold every variant's sessions
    ma = seq.memory_analysis()
    per_stage = [s.memory_analysis() for s in seq.stages.values()]
    assert ma.argument_size_in_bytes == max(m.argument_size_in_bytes for m in per_stage)
    assert ma.output_size_in_bytes == max(m.output_size_in_bytes for m in per_stage)
    assert ma.argument_size_in_bytes >= sum(a.nbytes for a in jax.tree_util.tree_leaves(sessions))
    with pytest.raises(TypeError):  # a compiled stage checks its arguments
        seq({v: {"x": s["x"][:2]} for v, s in sessions.items()}, env_params, prev)


def test_act_is_lowered_first_given_the_plan_shapes_and_they_are_checked():
    pipe = _toy_pipeline()
    sessions, env_params, prev = _args()
    expected = pipe(sessions, env_params, prev)
    f = sessions["low"]["x"].dtype
    plan_shapes = {v: {"p": jax.ShapeDtypeStruct((3,), f), "k": jax.ShapeDtypeStruct((3,), f)} for v in VARIANTS}
    assert stage_names(VARIANTS, act_first=True) == ("act", "gp:full", "policy:full", "gp:low", "policy:low")
    names = [name for name, _ in pipe.lower_stages(sessions, env_params, prev, plan_shapes)]
    assert names == list(stage_names(VARIANTS, act_first=True))
    compiled = pipe.lower(sessions, env_params, prev, plan_shapes).compile()
    for a, b in zip(jax.tree_util.tree_leaves(compiled(sessions, env_params, prev)),
                    jax.tree_util.tree_leaves(expected)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # plans of other shapes than the policy stage returns: refused, naming the stage
    wrong = dict(plan_shapes, full={"p": jax.ShapeDtypeStruct((3,), jnp.int32), "k": jax.ShapeDtypeStruct((3,), f)})
    with pytest.raises(ValueError, match="policy:full returns"):
        list(pipe.lower_stages(sessions, env_params, prev, wrong))


def test_pipeline_refuses_missing_stages():
    pipe = _toy_pipeline()
    stages = dict(pipe.stages)
    del stages["policy:full"]
    with pytest.raises(ValueError, match="missing stages.*policy:full"):
        LearnPipeline(VARIANTS, stages)


def test_row_buckets_run_the_stages_of_the_smallest_bucket_that_holds_the_rows():
    """Bucket stages ``gp:v@r`` fit on the first r rows; ``rows`` picks the smallest
    r >= rows, else the full-capacity stages. Toy: the GP 'fit' sums the rows it sees."""
    def gp(rows=None):
        return jax.jit(lambda s: {"w": jnp.sum(s["x"][:, :rows], axis=-1, keepdims=True)})

    def policy(s, model):
        return {"p": model["w"][:, 0], "k": s["x"][:, 0]}

    def act(sessions, plans, env_params, prev):
        return {v: (sessions[v]["x"], plans[v]["p"]) for v in sessions}

    stages = {"act": jax.jit(act)}
    for v in VARIANTS:
        stages[f"gp:{v}"], stages[f"policy:{v}"] = gp(), jax.jit(policy)
        for r in (2, 1):
            stages[f"gp:{v}@{r}"], stages[f"policy:{v}@{r}"] = gp(r), stages[f"policy:{v}"]
    pipe = LearnPipeline(VARIANTS, stages)
    assert pipe.buckets == (1, 2)
    assert [pipe.suffix(n) for n in (None, 0, 1, 2, 3)] == ["", "@1", "@1", "@2", ""]
    assert stage_names(VARIANTS, buckets=(2, 1))[:4] == ("gp:full@1", "policy:full@1", "gp:low@1", "policy:low@1")
    sessions = {v: {"x": jnp.arange(12.0).reshape(3, 4)} for v in VARIANTS}
    x = np.arange(12.0).reshape(3, 4)
    for rows, seen in ((1, 1), (2, 2), (3, 4), (None, 4)):
        out = pipe(sessions, 0.0, {v: () for v in VARIANTS}, rows=rows)
        np.testing.assert_array_equal(np.asarray(out["low"][1]), x[:, :seen].sum(1))
    # lowered stage by stage (the buckets first) and compiled, it gives the same
    names = [n for n, _ in pipe.lower_stages(sessions, 0.0, {v: () for v in VARIANTS})]
    assert names == list(stage_names(VARIANTS, buckets=(1, 2)))
    compiled = pipe.lower(sessions, 0.0, {v: () for v in VARIANTS}).compile()
    assert compiled.buckets == (1, 2)
    np.testing.assert_array_equal(np.asarray(compiled(sessions, 0.0, {v: () for v in VARIANTS}, rows=2)["full"][1]),
                                  x[:, :2].sum(1))
    del stages["policy:low@2"]
    with pytest.raises(ValueError, match="missing stages.*policy:low@2"):
        LearnPipeline(VARIANTS, stages)
