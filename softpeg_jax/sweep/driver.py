"""The sweep driver: ``run_sweep(config, out_dir)`` and ``report_interrupted(out_dir)``.

:func:`run_sweep` runs in four steps: :func:`start_sweep` (a new run folder,
or the latest checkpoint of one to resume), :func:`train_primitive` for each
primitive in turn (its random trials, then its learning trials and their
checkpoints), :func:`evaluate_sweep` (the learned policies and the learned
skill graph) and :func:`write_report` (results.json, table.md, the figures).
What the sweep has measured and learned so far travels between them as one
:class:`~softpeg_jax.sweep.state.SweepRecord`.
"""

from __future__ import annotations

import dataclasses
import json
import numbers
import os
import time
from typing import Any, Callable, NamedTuple

import jax
import numpy as np

from softpeg_jax import checkpoint as ckpt
from softpeg_jax import distributed as dist
from softpeg_jax.trainer.train import TrialMetrics
from softpeg_jax.sweep.background import BackgroundCompiler
from softpeg_jax.sweep.design import config_record, place_params, sweep_params
from softpeg_jax.sweep.evaluate import evaluate_policies, evaluation_chunk
from softpeg_jax.sweep.programs import PrimitivePrograms, previous_policies, programs_for, session_keys, sweep_env
from softpeg_jax.sweep.results import SweepResults, assemble_results, devices_line
from softpeg_jax.sweep.state import (SweepRecord, check_resumable, policies_from_tree, sessions_from_tree,
                                     trial_metrics_buffers, write_outputs)
from softpeg_jax.sweep_config import SweepConfig, read_sweep_config

# ``on_trial(primitive, trial, metrics)`` after each learning trial (1-based), with that
# trial's metrics ({variant: {name: (sessions, ...) array}}); a true result stops the sweep
TrialCallback = Callable[[str, int, dict], Any]


def metrics_to_host(m: TrialMetrics) -> dict[str, np.ndarray]:
    """A trial's metrics (on the host) as numpy arrays by name."""
    return {k: np.asarray(v) for k, v in m._asdict().items()}


def _log(msg: str) -> None:
    print(msg, flush=True)


class SweepSetting(NamedTuple):
    """What stays fixed while a sweep runs: its config, run folder, device layout and environment."""

    config: SweepConfig
    run: ckpt.RunFolder
    parallel: Any  # a softpeg_jax.distributed.Parallel, or None
    mesh: Any  # its mesh, or None
    layout: dist.SessionLayout
    env: Any
    env_params: Any  # one PegParams set, or one per session (a design grid)
    env_params_in: Any  # env_params on the layout's devices (replicated, or sharded like the sessions)
    progress: Callable[[str], None]  # silent but on the main process
    precompile: bool | int
    main: bool  # whether this process writes the run folder's files


class StartPoint(NamedTuple):
    """Where a sweep begins: after ``trial`` trials of primitive index ``primitive``, with
    their checkpointed ``sessions`` (empty: the primitive begins with its random trials)."""

    primitive: int
    trial: int
    sessions: dict


class PrimitiveStage(NamedTuple):
    """One primitive's part of the sweep: its index and name, its programs, the learn
    pipeline that runs its trials (background-compiled, or the programs' own ``jit``)
    and the earlier primitives' policies as laid out on the devices."""

    index: int
    primitive: str
    programs: PrimitivePrograms
    learn: Any
    prev_in: Any


def run_sweep(
    config: SweepConfig,
    out_dir: str,
    resume: bool = False,
    progress: Callable[[str], None] = _log,
    on_trial: TrialCallback | None = None,
    parallel=None,
    precompile: bool | int = False,
) -> dict:
    """Run (or resume) the sweep; write the run folder; return the results dict.

    Args:
      config: the sweep.
      out_dir: run folder (created; must be empty or absent unless ``resume``).
      resume: continue from the latest checkpoint in ``out_dir``.
      progress: called with one line per trial.
      on_trial: called after each learning trial as ``on_trial(primitive, trial,
        metrics)`` (``trial``: 1 for the first learning trial; ``metrics``: its
        ``{variant: {name: (sessions, ...) array}}``). A true result stops the
        sweep there with that trial's checkpoint and returns ``{}`` (``resume``
        continues from it); an exception propagates like an interrupt. In a
        multi-process run it must give the same answer on every process.
      parallel: a :class:`softpeg_jax.distributed.Parallel` (sessions sharded
        over a device mesh spanning every process, chunking, remat); ``None``:
        one device. In a multi-process run every process calls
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
      ``{"results": {primitive: {variant: {...}}}, "evaluation": ..., "timing": ...}``
      (:meth:`SweepResults.to_json`; ``{}`` when ``on_trial`` stopped the sweep);
      ``timing`` (seconds of wall time): ``{primitive}/init_s`` (the random
      trials), ``{primitive}/learn_s`` (the learning trials, checkpoints
      included), ``{primitive}/checkpoint_s`` (the host's time in its saves,
      which overlap the next trial), ``evaluation_s``, ``graph_s`` (the learned
      skill graph's runs, when the sweep learns all three primitives), and with
      ``precompile`` the ``background/...`` entries above.
    """
    precompile = checked_precompile(config, precompile)
    setting, state = start_sweep(config, os.path.abspath(out_dir), resume, parallel, progress, precompile)
    record = SweepRecord.from_checkpoint(state, config)
    start = start_point(state)
    compiled = None
    stage = None  # stays None when a resumed run had finished every primitive (evaluation left)
    try:
        for pi in range(start.primitive, len(config.primitives)):
            prev_in, programs = prepare_primitive(setting, record, pi)
            if precompile and compiled is None:
                compiled = background_compiler(setting, record, start.primitive)
            stage = primitive_stage(config, pi, programs, prev_in, compiled)
            if train_primitive(setting, record, stage, start if pi == start.primitive else None, on_trial):
                setting.run.close()
                if compiled is not None:
                    compiled.close()
                return {}
        if precompile and compiled is None:  # resumed after the last primitive: the evaluation programs
            compiled = background_compiler(setting, record, start.primitive)
        evaluation, graph, clips = evaluate_sweep(setting, record, compiled)
    except BaseException:  # interrupted or failed: drop the queued compilations, do not wait
        if compiled is not None:
            compiled.close(wait=False)
        raise
    results = SweepResults(config, record, evaluation, graph, peak_device_memory(),
                           parallel_layout(setting, stage))
    return write_report(setting, results, clips)


def checked_precompile(config: SweepConfig, precompile) -> bool | int:
    """``run_sweep``'s ``precompile`` (a bool, or an int of compile workers), checked, and
    the config's precision checked against JAX's; ValueError before any work."""
    if not isinstance(precompile, (bool, numbers.Integral)) or precompile < 0:
        raise ValueError(f"precompile must be a bool or a positive int (compile workers; 0: off), "
                         f"got {precompile!r}")
    if config.float64 != bool(jax.config.jax_enable_x64):
        raise ValueError(
            f"SweepConfig.float64={config.float64} but jax_enable_x64={jax.config.jax_enable_x64}; "
            "set jax.config.update('jax_enable_x64', True) before running a float64 sweep")
    return precompile if isinstance(precompile, bool) else int(precompile)


def start_sweep(config: SweepConfig, out_dir: str, resume: bool, parallel, progress,
                precompile: bool | int) -> tuple[SweepSetting, dict | None]:
    """The sweep's setting and, for ``resume``, its latest checkpoint (None: none yet).

    Creates the run folder (``resume``: checks that its config is ``config`` and
    that it is writable); every process waits for process 0 to have done so."""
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
        run.create(config_record(config))
    dist.barrier("softpeg-run-folder")
    env = sweep_env(config)
    dist.localise_env_model(env)
    env_params = sweep_params(config)  # one set, or one per session of a design grid
    setting = SweepSetting(config, run, parallel, mesh, layout, env, env_params, place_params(layout, env_params),
                           progress, precompile, main)
    try:
        state = run.restore_latest() if resume else None
    except ckpt.CheckpointError:
        run.close()  # stop orbax's background threads before the error propagates
        raise
    if resume and state is None:
        progress(f"no checkpoint in {out_dir} yet; starting from the beginning")
    return setting, state


def start_point(state: dict | None) -> StartPoint:
    """Where a sweep with the restored checkpoint ``state`` begins (None: at the start)."""
    if state is None:
        return StartPoint(0, 0, {})
    return StartPoint(int(state["progress"]["primitive"]), int(state["progress"]["trial"]), state["sessions"])


def prepare_primitive(setting: SweepSetting, record: SweepRecord, pi: int) -> tuple[Any, PrimitivePrograms]:
    """Primitive index ``pi``'s earlier policies (on the devices) and programs; this
    device noted among those that it trains on."""
    config = setting.config
    primitive = config.primitives[pi]
    record.note_device(primitive, jax.devices()[0].device_kind)
    prev_in = setting.layout.put(previous_policies(config, primitive, record.policies))
    return prev_in, programs_for(config, primitive, setting.parallel, setting.mesh, setting.layout,
                                 setting.env_params_in, prev_in)


def primitive_stage(config: SweepConfig, pi: int, programs: PrimitivePrograms, prev_in,
                    compiled: BackgroundCompiler | None) -> PrimitiveStage:
    """Primitive index ``pi``'s stage, with the background-compiled learn pipeline where
    there is one (waited for here: the random trials run its act stage too)."""
    primitive = config.primitives[pi]
    learn = programs.learn if compiled is None else compiled.program(primitive, "learn", programs.learn)
    return PrimitiveStage(pi, primitive, programs, learn, prev_in)


def background_compiler(setting: SweepSetting, record: SweepRecord, start_pi: int) -> BackgroundCompiler:
    """The background compilation of the programs from primitive index ``start_pi`` on."""
    return BackgroundCompiler(setting.config, setting.parallel, setting.mesh, setting.layout,
                              setting.env_params_in, record.policies, start_pi, progress=setting.progress,
                              workers=None if setting.precompile is True else setting.precompile)


def train_primitive(setting: SweepSetting, record: SweepRecord, stage: PrimitiveStage,
                    start: StartPoint | None, on_trial: TrialCallback | None) -> bool:
    """Train one primitive: its random trials (or its sessions at ``start``), its learning
    trials; then its policies into ``record`` and a checkpoint at the next primitive.
    True when ``on_trial`` stopped the sweep (the primitive unfinished)."""
    config, primitive = setting.config, stage.primitive
    if start is not None and start.sessions:
        sessions = setting.layout.put(sessions_from_tree(start.sessions, stage.programs, config))
        done = start.trial
        setting.progress(f"[{primitive}] resumed at trial {done}/{config.n_random_trials + config.n_learning_trials}")
    else:
        sessions, done = random_trials(setting, record, stage), config.n_random_trials
    t_learn = time.perf_counter()
    sessions, stopped = learning_trials(setting, record, stage, sessions, done, on_trial)
    if stopped:
        return True
    record.timing[f"{primitive}/learn_s"] = record.timing.get(f"{primitive}/learn_s", 0.0) + (
        time.perf_counter() - t_learn)
    record.policies[primitive] = setting.layout.get({v: s.policy for v, s in sessions.items()})
    setting.run.save(record.checkpoint(stage.index + 1, 0, {}))
    return False


def random_trials(setting: SweepSetting, record: SweepRecord, stage: PrimitiveStage) -> dict:
    """Run the primitive's random trials; their metrics (and room for the learning
    trials') into ``record``; returns the sessions."""
    config, layout, primitive = setting.config, setting.layout, stage.primitive
    t0 = time.perf_counter()
    keys = layout.put(session_keys(config, stage.index))
    out = stage.programs.init(keys, setting.env_params_in, stage.prev_in, act=stage.learn.stages["act"])
    sessions = {v: o[0] for v, o in out.items()}
    host = layout.get({v: o[1] for v, o in out.items()})
    n_trials = config.n_random_trials + config.n_learning_trials
    record.metrics[primitive] = {v: trial_metrics_buffers(metrics_to_host(m), n_trials) for v, m in host.items()}
    jax.block_until_ready(sessions)
    record.timing[f"{primitive}/init_s"] = time.perf_counter() - t0
    setting.progress(f"[{primitive}] random trials done ({config.n_random_trials}) in "
                     f"{record.timing[f'{primitive}/init_s']:.1f}s")
    return sessions


def learning_trials(setting: SweepSetting, record: SweepRecord, stage: PrimitiveStage, sessions: dict,
                    done: int, on_trial: TrialCallback | None) -> tuple[dict, bool]:
    """Run the primitive's learning trials from trial ``done`` on; returns the sessions and
    whether ``on_trial`` stopped them.

    A trial's checkpoint is written after the next trial is dispatched, so the
    host's save (orbax, the digests) overlaps the device's work instead of
    idling it; an exception or interrupt anywhere in the loop still writes it.
    """
    config, layout, primitive = setting.config, setting.layout, stage.primitive
    pending: dict | None = None  # the latest trial's checkpoint, not yet saved
    stopped = False
    try:
        while done < config.n_random_trials + config.n_learning_trials and not stopped:
            t0 = time.perf_counter()
            out = stage.learn(sessions, setting.env_params_in, stage.prev_in, rows=done * stage.programs.horizon)
            held, pending = pending, None  # cleared first: a failed save is not retried
            save_checkpoint(setting.run, record.timing, primitive, held)  # while this trial runs
            sessions = {v: o[0] for v, o in out.items()}
            trial = record_trial(record, primitive, layout.get({v: o[1] for v, o in out.items()}), done)
            done += 1
            dt = time.perf_counter() - t0
            if config.checkpoint_every and (done - config.n_random_trials) % config.checkpoint_every == 0:
                pending = record.checkpoint(stage.index, done, layout.get(sessions), snapshot=True)
            setting.progress(trial_line(config, record, primitive, done, dt))
            stopped = bool(on_trial is not None and on_trial(primitive, done - config.n_random_trials, trial))
            if stopped and pending is None:
                pending = record.checkpoint(stage.index, done, layout.get(sessions))
    finally:
        save_checkpoint(setting.run, record.timing, primitive, pending)  # the last trial's, or before an exception
    if stopped:
        setting.progress(f"[{primitive}] stopped after trial {done - config.n_random_trials}/"
                         f"{config.n_learning_trials} (checkpoint at trial {done})")
    return sessions, stopped


def save_checkpoint(run: ckpt.RunFolder, timing: dict, primitive: str, state: dict | None) -> None:
    """Save the checkpoint ``state`` (None: nothing to save), adding the host's seconds
    in the save to ``timing[f"{primitive}/checkpoint_s"]``."""
    if state is None:
        return
    t = time.perf_counter()
    run.save(state)
    timing[f"{primitive}/checkpoint_s"] = timing.get(f"{primitive}/checkpoint_s", 0.0) + time.perf_counter() - t


def record_trial(record: SweepRecord, primitive: str, host: dict, done: int) -> dict:
    """Write a trial's metrics (``host``: variant -> TrialMetrics) into column ``done``
    of the record's arrays; returns them as ``{variant: {name: array}}``."""
    trial = {v: metrics_to_host(hm) for v, hm in host.items()}
    for v, m in trial.items():
        for k, a in m.items():
            record.metrics[primitive][v][k][:, done] = a
    return trial


def trial_line(config: SweepConfig, record: SweepRecord, primitive: str, done: int, seconds: float) -> str:
    """The progress line of the learning trial that made it ``done`` trials: per variant
    the mean error and success rate over the sessions."""
    metrics = record.metrics[primitive]
    summary = "  ".join(
        f"{v}: err {np.nanmean(metrics[v]['error'][:, done - 1]):.4f}"
        f" succ {np.mean(metrics[v]['success'][:, done - 1]):.2f}"
        for v in config.variants
    )
    return (f"[{primitive}] trial {done - config.n_random_trials}/{config.n_learning_trials}"
            f" ({seconds:.1f}s)  {summary}")


def evaluate_sweep(setting: SweepSetting, record: SweepRecord,
                   compiled: BackgroundCompiler | None) -> tuple[dict, dict | None, dict | None]:
    """Evaluate the learned policies and the learned skill graph; returns the evaluation,
    the graph's summary and clips (None without the graph). Their seconds, and the
    background compilations', go into ``record.timing``."""
    t0 = time.perf_counter()
    evaluation = evaluate_policies(setting.config, setting.env, setting.env_params, record.policies,
                                   setting.progress, parallel=setting.parallel, compiled=compiled)
    record.timing["evaluation_s"] = time.perf_counter() - t0  # the waits for its programs included
    graph, clips = _learned_graph(setting.config, record.policies, record.timing, setting.progress)
    if compiled is not None:
        compiled.close()
        record.timing.update({f"background/{k}": v for k, v in compiled.seconds.items()})
    return evaluation, graph, clips


def peak_device_memory() -> int | None:
    """This process's peak memory in use on its first device (None where not reported, as on CPU)."""
    stats = getattr(jax.local_devices()[0], "memory_stats", lambda: None)() or {}
    return int(stats["peak_bytes_in_use"]) if "peak_bytes_in_use" in stats else None


def parallel_layout(setting: SweepSetting, stage: PrimitiveStage | None) -> dict | None:
    """results.json's ``parallel``: the mesh's devices and processes, the padding, the
    session chunk and remat (None without a mesh)."""
    if setting.mesh is None:
        return None
    return {
        "n_devices": int(setting.mesh.size), "n_processes": int(jax.process_count()),
        "padded_sessions": int(setting.layout.n_pad),
        # the learning programs' chunk, or (a resume with only the evaluation left) the evaluation's
        "session_chunk": (evaluation_chunk(setting.parallel) if stage is None
                          else stage.programs.session_chunk),
        "remat": bool(setting.parallel.remat),
    }


def write_report(setting: SweepSetting, results: SweepResults, clips: dict | None) -> dict:
    """Write the run folder's outputs (process 0) and close it; returns results.json's document."""
    doc = results.to_json()
    if setting.main:
        write_outputs(setting.run, doc, clips)
    dist.barrier("softpeg-outputs")
    setting.run.close()
    return doc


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
    evaluation = evaluate_policies(sub, sweep_env(config), sweep_params(config), policies, progress)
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
