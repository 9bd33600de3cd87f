"""Evaluation of the learned policies at the end of a sweep."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from softpeg_jax import distributed as dist
from softpeg_jax.envs import primitives as P
from softpeg_jax.names import LEARNED
from softpeg_jax.sweep_config import SweepConfig
from softpeg_jax.sweep.design import place_params, split_cells, tile_cells
from softpeg_jax.sweep.programs import PrimitivePrograms, previous_policies, primitive_programs


def _log(msg: str) -> None:
    print(msg, flush=True)


def evaluation_config(config: SweepConfig) -> SweepConfig:
    """The evaluation's protocol: sequential whenever the primitives are the learned chain's prefix."""
    if tuple(config.primitives) == LEARNED[: len(config.primitives)]:
        return dataclasses.replace(config, protocol="sequential")
    return config


def evaluation_chunk(parallel) -> int | None:
    """The evaluation programs' session chunk: ``"auto"`` resolves to no chunking."""
    return None if parallel.session_chunk == "auto" else parallel.session_chunk


def evaluation_programs(seq: SweepConfig, primitive: str, parallel, mesh) -> PrimitivePrograms:
    if parallel is None:
        return primitive_programs(seq, primitive)
    return primitive_programs(seq, primitive, mesh, evaluation_chunk(parallel), parallel.remat)


def evaluation_keys(config: SweepConfig, pi: int) -> dict[str, jax.Array]:
    """variant -> (n_sessions, eval_runs) keys of primitive ``pi``'s evaluation runs
    (for each master seed in turn, from the seed + 10 000; the same in every design cell)."""
    def of_seed(seed):
        base = jax.random.fold_in(jax.random.PRNGKey(seed + 10_000), pi)
        return {v: jax.random.split(jax.random.fold_in(base, i), (config.n_seeds, config.eval_runs))
                for i, v in enumerate(config.variants)}

    per_seed = [of_seed(s) for s in config.seeds]
    if len(per_seed) == 1:
        return tile_cells(config, per_seed[0])
    return tile_cells(config, {v: jnp.concatenate([k[v] for k in per_seed]) for v in config.variants})


def evaluate_policies(config, env, env_params, policies, progress=_log, parallel=None,
                      compiled=None) -> dict:
    """Success rates of the learned policies: ``eval_runs`` runs per session.

    Under the sequential protocol each primitive starts where the learned
    earlier ones end, as in the paper's skill-graph evaluation (8/10, 9/10,
    10/10 on the real robot); otherwise from its own start distribution.
    Per primitive and variant: ``success_rate`` (its own success condition at
    its end, and its error condition never met: the run never left the
    primitive's operating range, checked before every control step and after
    the last), ``left_range_rate`` (runs that left it),
    ``chain_success_rate`` (every primitive of the chain succeeded so in the
    same run) and ``graph_success_rate`` (every hand-over held as in
    :func:`softpeg_jax.envs.skill_graph.run_skill_graph`: transition of a
    primitive and pre-condition of the next, no error condition on the way;
    then success). The two chain rates equal ``success_rate`` for a direct start. ``compiled``: a
    :class:`BackgroundCompiler` that holds the evaluation programs. ``env_params``: one
    PegParams set, or with a design grid one per session
    (:func:`~softpeg_jax.sweep.design.sweep_params`); then each variant's document
    also holds ``"cells"``, the same document of each cell's sessions.
    """
    seq = evaluation_config(config)

    mesh = None if parallel is None else parallel.resolved_mesh()
    layout = dist.SessionLayout(config.n_sessions, mesh)
    out: dict[str, dict[str, dict]] = {}
    for pi, primitive in enumerate(config.primitives):
        progs = evaluation_programs(seq, primitive, parallel, mesh)
        evaluate = progs.evaluate if compiled is None else compiled.program(primitive, "evaluate",
                                                                            progs.evaluate)
        prev = previous_policies(seq, primitive, policies)
        final = layout.get(evaluate(
            layout.put({v: policies[primitive][v] for v in config.variants}),
            place_params(layout, env_params), layout.put(evaluation_keys(config, pi)), layout.put(prev)))
        chain = progs.chain  # the primitives the evaluation episode ran, this one last
        out[primitive] = {}
        for v, (obs, left) in final.items():
            obs, left = np.asarray(obs), np.asarray(left)  # (sessions, runs, stages, 6), (..., stages)
            row = evaluation_summary(chain, obs, left, seq.protocol)
            if config.design:
                row["cells"] = [evaluation_summary(chain, o, lf, seq.protocol)
                                for o, lf in split_cells(config, (obs, left))]
            out[primitive][v] = row
            progress(f"[eval {primitive}/{v}] success {row['success_rate']:.2f}; chain "
                     f"{'→'.join(sp.name for sp in chain)}: all succeed {row['chain_success_rate']:.2f}, "
                     f"with hand-over conditions {row['graph_success_rate']:.2f}; {obs.shape[0] * obs.shape[1]} "
                     f"runs ({seq.protocol} starts)")
    return out


def evaluation_summary(chain: tuple, obs: np.ndarray, left: np.ndarray, protocol: str) -> dict:
    """One variant's evaluation document from its runs: ``obs`` (sessions, runs, stages,
    6), the observation at the end of each stage of ``chain`` (the primitives' specs,
    this one last); ``left`` (sessions, runs, stages) bool, whether the stage left its
    operating range (see :func:`evaluate_policies` for the rates)."""
    spec = chain[-1]
    # a stage succeeds if it meets its success condition at its end and never met its
    # error condition on the way (the skill graph sends such a run back to the pre-condition)
    stage_ok = np.stack([np.asarray(P.success(sp, obs[..., i, :]))
                         for i, sp in enumerate(chain)], axis=-1) & ~left  # (sessions, runs, stages)
    # the skill graph's hand-over: transition of stage i and pre-condition of i + 1
    handover = [np.asarray(P.transition(sp, obs[..., i, :]) & P.precondition(chain[i + 1], obs[..., i, :]))
                for i, sp in enumerate(chain[:-1])]
    graph_ok = np.all(np.stack(handover + [stage_ok[..., -1]], axis=-1), axis=-1) & ~np.any(left, -1)
    err = np.abs(obs[..., -1, spec.important_idx] - spec.target[spec.important_idx])
    succ = stage_ok[..., -1]
    return {
        "success_rate": float(np.mean(succ)),
        "success_per_session": np.mean(succ, axis=1).tolist(),
        "left_range_rate": float(np.mean(left[..., -1])),
        "chain": [sp.name for sp in chain],
        "chain_success_rate": float(np.mean(np.all(stage_ok, axis=-1))),
        "graph_success_rate": float(np.mean(graph_ok)),
        "error_mean": float(np.nanmean(err)),
        "start": protocol,
    }
