"""The sweep driver: ``run_sweep(config, out_dir)`` and ``report_interrupted(out_dir)``."""

from __future__ import annotations

import dataclasses
import json
import numbers
import os
import time
from typing import Any, Callable

import jax
import numpy as np

from softpeg_jax import checkpoint as ckpt
from softpeg_jax import distributed as dist
from softpeg_jax.envs import default_params
from softpeg_jax.trainer.train import TrialMetrics
from softpeg_jax.sweep.background import BackgroundCompiler
from softpeg_jax.sweep.evaluate import evaluate_policies, evaluation_chunk
from softpeg_jax.sweep.programs import previous_policies, programs_for, session_keys, sweep_env
from softpeg_jax.sweep.results import assemble_results, devices_line
from softpeg_jax.sweep.state import check_resumable, policies_from_tree, sessions_from_tree, sweep_state, write_outputs
from softpeg_jax.sweep_config import SweepConfig, read_sweep_config


# --------------------------------------------------------------------------- driver


def metrics_to_host(m: TrialMetrics) -> dict[str, np.ndarray]:
    return {k: np.asarray(v) for k, v in m._asdict().items()}



def _log(msg: str) -> None:
    print(msg, flush=True)


def run_sweep(
    config: SweepConfig,
    out_dir: str,
    resume: bool = False,
    progress: Callable[[str], None] = _log,
    stop_after_trials: int | None = None,
    parallel=None,
    precompile: bool | int = False,
) -> dict:
    """Run (or resume) the sweep; write the run folder; return the results dict.

    Args:
      config: the sweep.
      out_dir: run folder (created; must be empty or absent unless ``resume``).
      resume: continue from the latest checkpoint in ``out_dir``.
      progress: called with one line per trial.
      stop_after_trials: stop (as if interrupted) after this many trials in this
        call, checkpoint included; for tests of resume.
      parallel: a :class:`softpeg_jax.distributed.Parallel` (sessions sharded
        over a device mesh spanning every process, chunking, remat); ``None``:
        one device, as before. In a multi-process run every process calls
        ``run_sweep`` with the same arguments; process 0 writes the run
        folder's files, all of them take part in the orbax checkpoints.
      precompile: compile the programs (every primitive's learn pipeline,
        whose act stage also runs the random trials, and the evaluation
        programs) ahead of time in the background while the earlier ones run;
        the loop then calls those executables. ``True``:
        :func:`default_compile_workers` compilations at once; an int: that
        many. The same programs as the loop's own ``jit``; on XLA:CPU the
        results have been seen to differ from the jit's in the last bits
        (about 1e-11 relative in GP hyperparameters). ``timing`` then holds
        ``background/{primitive}/{kind}_compile_s`` (lowering + compilation;
        for ``learn``, the wall time from the start of its lowering to the
        end of its last stage's compilation, each stage's own as
        ``learn.{stage}_compile_s``) and ``_wait_s`` (how long the loop
        waited for that program).

    Returns:
      ``{"results": {primitive: {variant: {...}}}, "evaluation": ..., "timing": ...}``;
      ``timing`` (seconds of wall time): ``{primitive}/init_s`` (the random
      trials), ``{primitive}/learn_s`` (the learning trials, checkpoints
      included), ``{primitive}/checkpoint_s`` (the host's time in its saves,
      which overlap the next trial), ``evaluation_s``, ``graph_s`` (the learned
      skill graph's runs, when the sweep learns all three primitives), and with
      ``precompile`` the ``background/...`` entries above.
    """
    out_dir = os.path.abspath(out_dir)
    if not isinstance(precompile, (bool, numbers.Integral)) or precompile < 0:
        raise ValueError(f"precompile must be a bool or a positive int (compile workers; 0: off), "
                         f"got {precompile!r}")
    if not isinstance(precompile, bool):
        precompile = int(precompile)
    if config.float64 != bool(jax.config.jax_enable_x64):
        raise ValueError(
            f"SweepConfig.float64={config.float64} but jax_enable_x64={jax.config.jax_enable_x64}; "
            "set jax.config.update('jax_enable_x64', True) before running a float64 sweep")

    mesh = None if parallel is None else parallel.resolved_mesh()
    layout = dist.SessionLayout(config.n_sessions, mesh)
    main = dist.is_main_process()
    if not main:
        progress = lambda s: None  # noqa: E731
    run = ckpt.RunFolder(out_dir)
    if resume:
        check_resumable(run, config)
        if main:
            run.check_writable()
    elif main:
        run.create(config.to_json())
    dist.barrier("softpeg-run-folder")

    env = sweep_env(config)
    dist.localise_env_model(env)
    env_params = default_params()
    env_params_in = layout.replicate(env_params)
    n_trials = config.n_random_trials + config.n_learning_trials
    try:
        state = run.restore_latest() if resume else None
    except ckpt.CheckpointError:
        run.close()  # stop orbax's background threads before the error propagates
        raise
    if resume and state is None:
        progress(f"no checkpoint in {out_dir} yet; starting from the beginning")
    policies: dict[str, dict[str, Any]] = (
        {} if state is None else policies_from_tree(state["policies"], config))
    metrics: dict[str, dict[str, dict[str, np.ndarray]]] = {} if state is None else state["metrics"]
    timing: dict[str, float] = {} if state is None else dict(state.get("timing", {}))
    trained_on: dict[str, str] = {} if state is None else dict(state.get("trained_on", {}))
    here = jax.devices()[0].device_kind
    trials_this_call = 0

    start_pi = 0 if state is None else int(state["progress"]["primitive"])
    compiled = None
    progs = None  # stays None when a resumed run had finished every primitive (evaluation left)

    def start_background():
        return BackgroundCompiler(config, parallel, mesh, layout, env_params_in, policies, start_pi,
                                   progress=progress, workers=None if precompile is True else precompile)

    try:
        for pi, primitive in enumerate(config.primitives):
            if pi < start_pi:
                continue  # finished before the interruption
            if here not in trained_on.get(primitive, "").split(" + "):
                trained_on[primitive] = " + ".join(filter(None, (trained_on.get(primitive), here)))
            prev = previous_policies(config, primitive, policies)
            prev_in = layout.put(prev)
            progs = programs_for(config, primitive, parallel, mesh, layout, env_params_in, prev_in)
            if precompile and compiled is None:
                compiled = start_background()
            # the random trials run the learn pipeline's act stage too: wait for it here
            learn = progs.learn if compiled is None else compiled.program(primitive, "learn", progs.learn)
            if state is not None and state["progress"]["primitive"] == pi and state["sessions"]:
                sessions = layout.put(
                    sessions_from_tree(state["sessions"], progs, config))
                done = int(state["progress"]["trial"])
                progress(f"[{primitive}] resumed at trial {done}/{n_trials}")
            else:
                t0 = time.perf_counter()
                keys = layout.put(session_keys(config, pi))
                out = progs.init(keys, env_params_in, prev_in, act=learn.stages["act"])
                sessions = {v: o[0] for v, o in out.items()}
                host = layout.get({v: o[1] for v, o in out.items()})
                metrics[primitive] = {
                    v: alloc_metrics(metrics_to_host(m), n_trials) for v, m in host.items()
                }
                jax.block_until_ready(sessions)
                timing[f"{primitive}/init_s"] = time.perf_counter() - t0
                done = config.n_random_trials
                progress(f"[{primitive}] random trials done ({done}) in {timing[f'{primitive}/init_s']:.1f}s")
            t_learn = time.perf_counter()
            # A trial's checkpoint is written after the next trial is dispatched, so the
            # host's save (orbax, the digests) overlaps the device's work instead of
            # idling it; an exception or interrupt anywhere in the loop still writes it.
            pending: dict | None = None

            def flush() -> None:
                """Save the pending checkpoint, if any (cleared first: a failed save is not retried)."""
                nonlocal pending
                if pending is None:
                    return
                state_now, pending = pending, None
                t = time.perf_counter()
                run.save(state_now)
                timing[f"{primitive}/checkpoint_s"] = (
                    timing.get(f"{primitive}/checkpoint_s", 0.0) + time.perf_counter() - t)

            try:
                while done < n_trials:
                    if stop_after_trials is not None and trials_this_call >= stop_after_trials:
                        if pending is None:
                            pending = sweep_state(pi, done, layout.get(sessions), metrics, policies, timing, trained_on)
                        flush()
                        progress(f"stopped after {trials_this_call} trials (checkpoint at trial {done})")
                        run.close()
                        if compiled is not None:
                            compiled.close()
                        return {}
                    t0 = time.perf_counter()
                    out = learn(sessions, env_params_in, prev_in, rows=done * progs.horizon)
                    flush()  # the previous trial's checkpoint, while this one runs
                    sessions = {v: o[0] for v, o in out.items()}
                    host = layout.get({v: o[1] for v, o in out.items()})
                    for v, hm in host.items():
                        m = metrics_to_host(hm)
                        for k, a in m.items():
                            metrics[primitive][v][k][:, done] = a
                    done += 1
                    trials_this_call += 1
                    dt = time.perf_counter() - t0
                    if config.checkpoint_every and (done - config.n_random_trials) % config.checkpoint_every == 0:
                        pending = sweep_state(pi, done, layout.get(sessions), copy_metrics(metrics), policies,
                                         dict(timing), trained_on)
                    summary = "  ".join(
                        f"{v}: err {np.nanmean(metrics[primitive][v]['error'][:, done - 1]):.4f}"
                        f" succ {np.mean(metrics[primitive][v]['success'][:, done - 1]):.2f}"
                        for v in config.variants
                    )
                    progress(f"[{primitive}] trial {done - config.n_random_trials}/{config.n_learning_trials}"
                             f" ({dt:.1f}s)  {summary}")
            finally:
                flush()  # the last trial's, or the one before an exception
            timing[f"{primitive}/learn_s"] = timing.get(f"{primitive}/learn_s", 0.0) + (
                time.perf_counter() - t_learn)
            policies[primitive] = layout.get({v: s.policy for v, s in sessions.items()})
            run.save(sweep_state(pi + 1, 0, {}, metrics, policies, timing, trained_on))
            state = None

        if precompile and compiled is None:  # resumed after the last primitive: the evaluation programs
            compiled = start_background()
        t0 = time.perf_counter()
        evaluation = evaluate_policies(config, env, env_params, policies, progress, parallel=parallel,
                                       compiled=compiled)
        timing["evaluation_s"] = time.perf_counter() - t0  # the waits for its programs included
        graph, clips = _learned_graph(config, policies, timing, progress)
        if compiled is not None:
            compiled.close()
            timing.update({f"background/{k}": v for k, v in compiled.seconds.items()})
    except BaseException:  # interrupted or failed: drop the queued compilations, do not wait
        if compiled is not None:
            compiled.close(wait=False)
        raise
    results = assemble_results(config, metrics, evaluation, timing, trained_on, graph)
    stats = getattr(jax.local_devices()[0], "memory_stats", lambda: None)() or {}
    if "peak_bytes_in_use" in stats:  # this process's peak on its first device (None on CPU)
        results["peak_device_memory_bytes"] = int(stats["peak_bytes_in_use"])
    if mesh is not None:
        results["parallel"] = {
            "n_devices": int(mesh.size), "n_processes": int(jax.process_count()),
            "padded_sessions": int(layout.n_pad),
            # the learning programs' chunk, or (a resume with only the evaluation left) the evaluation's
            "session_chunk": evaluation_chunk(parallel) if progs is None else progs.session_chunk,
            "remat": bool(parallel.remat),
        }
    if main:
        write_outputs(run, results, clips)
    dist.barrier("softpeg-outputs")
    run.close()
    return results


def report_interrupted(out_dir: str, progress: Callable[[str], None] = _log,
                       device: str | None = None) -> dict:
    """Results of the primitives an interrupted run has FINISHED, from its latest checkpoint.

    Evaluates their learned policies here (``eval_runs`` per session, as
    :func:`run_sweep` does), writes ``results.json`` (with ``"partial"``:
    finished and planned primitives), ``table.md`` and ``fig4.png`` into the run
    folder and returns the results. A later ``--resume`` of the run is unaffected
    (it reads only config and checkpoints) and overwrites these files at the end.

    A run that trained every primitive but stopped before writing its outputs
    (interrupted during the evaluation) is reported in full, without
    ``"partial"``. Every report's results carry ``"reported_from_checkpoint":
    true``. A finished run is refused: the ``results.json`` that the run itself
    wrote (with its timing and layout, which a report cannot rebuild) is never
    overwritten; an earlier report's is.

    Args:
      out_dir: run folder. device: the device kind the run trained on (default:
        recorded in the checkpoint, else "unrecorded").

    Raises:
      CheckpointError: no or unreadable checkpoint. ValueError: no primitive
      finished, or the run is complete (its results.json is there).
    """
    run = ckpt.RunFolder(out_dir)
    config = read_sweep_config(run)
    if os.path.isfile(os.path.join(run.path, "results.json")):
        with open(os.path.join(run.path, "results.json")) as f:
            try:
                written = json.load(f)
            except json.JSONDecodeError:
                written = None
        if isinstance(written, dict) and not {"partial", "reported_from_checkpoint"} & set(written):
            raise ValueError(f"run {out_dir} is complete: its results are in {run.path}/results.json "
                             "and table.md (--report is for interrupted runs; it would overwrite them)")
    if config.float64 != bool(jax.config.jax_enable_x64):
        raise ValueError(f"run {out_dir} is float64={config.float64}; set jax_enable_x64 to match")
    run.check_writable()  # before any work, not when the outputs are written
    try:
        return _report_from_checkpoint(run, config, out_dir, progress, device)
    finally:
        run.close()  # stops orbax's threads, also when a check below fails


def _report_from_checkpoint(run, config, out_dir, progress, device) -> dict:
    state = run.restore_latest()
    if state is None:
        raise ckpt.CheckpointError(f"run folder {out_dir} has no checkpoint yet")
    done = tuple(config.primitives[: int(state["progress"]["primitive"])])
    if not done:
        raise ValueError(f"run {out_dir} has not finished any primitive yet "
                         f"(it is at trial {state['progress']['trial']} of {config.primitives[0]})")
    missing = [p for p in done if p not in state["policies"] or p not in state["metrics"]]
    if missing:
        raise ckpt.CheckpointError(
            f"the checkpoint of {out_dir} holds no results of {', '.join(missing)}, which its config.json "
            f"lists as finished (primitives {list(config.primitives)}): the config does not match the "
            "checkpoint (edited by hand?)")
    sub = dataclasses.replace(config, primitives=done)
    policies = policies_from_tree(state["policies"], config)
    evaluation = evaluate_policies(sub, sweep_env(config), default_params(), policies, progress)
    graph, clips = _learned_graph(sub, policies, {}, progress)
    results = assemble_results(sub, {p: state["metrics"][p] for p in done}, evaluation,
                               state.get("timing", {}), state.get("trained_on", {}), graph)
    results["device"] = device or devices_line(results["trained_on"]) or state.get("device", "unrecorded")
    results["evaluated_on"] = jax.devices()[0].device_kind
    if len(done) < len(config.primitives):
        results["partial"] = {"finished": list(done), "planned": list(config.primitives)}
    results["config"] = config.to_json()
    results["reported_from_checkpoint"] = True
    write_outputs(run, results, clips)
    return results


def _learned_graph(config: SweepConfig, policies: dict, timing: dict, progress) -> tuple[dict | None, dict | None]:
    """The learned skill graph's summary and clips, when the sweep learned every primitive
    of it (``config.graph_runs`` runs per session; its seconds into ``timing["graph_s"]``)."""
    from softpeg_jax.sweep.graph import evaluate_graph, has_graph

    if not has_graph(config) or config.graph_runs == 0:
        return None, None
    t0 = time.perf_counter()
    out = evaluate_graph(config, policies, config.graph_runs, config.graph_retries, progress)
    timing["graph_s"] = time.perf_counter() - t0
    return out



def alloc_metrics(random_part: dict[str, np.ndarray], n_trials: int) -> dict[str, np.ndarray]:
    """Full (sessions, n_trials, ...) arrays with the random trials filled in."""
    out = {}
    for k, a in random_part.items():
        full_shape = (a.shape[0], n_trials) + a.shape[2:]
        fill = False if a.dtype == bool else np.nan
        buf = np.full(full_shape, fill, dtype=a.dtype)
        buf[:, : a.shape[1]] = a
        out[k] = buf
    return out



def copy_metrics(metrics: dict) -> dict:
    """A copy of the host metrics (primitive -> variant -> name -> array) that later trials'
    in-place writes do not reach."""
    return {p: {v: {k: np.array(a) for k, a in m.items()} for v, m in pv.items()}
            for p, pv in metrics.items()}
