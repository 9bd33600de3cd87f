"""Stage benchmark of one PILCO learning trial at a sweep preset's sizes.

For each primitive, times (compilation excluded, reported separately):

* ``learn``: the sweep's own programs (``PrimitivePrograms.learn``: every
  variant's sessions, GP fit → policy optimisation → MJX episode → record;
  a pipeline of stage programs, compiled side by side with
  ``default_compile_workers()`` threads: its compile time is their wall time);
* per variant, its stages alone, vmapped over the sessions: ``gp_fit``
  (``fit_gp``), ``policy_opt`` (``optimise_policy``), ``episode`` (the MJX
  rollout of the policy, ``Trainer.runs.run_policy``);
* ``episodes``: every variant's episodes together on one batched MJX step,
  as the learn program runs them, and their share of the learn trial;

for the code of this checkout ("current") and, with ``--baseline REV``, for
the package as of git revision REV (a before/after comparison), run right
after in a subprocess from a ``git worktree`` of REV with the same arguments, so that both sets of rows
come from one run on one machine. It prints one table with the
FLOP count of the trial as implemented (fixed-capacity buffer: every trial
works on the full capacity N), the achieved rate and its fraction of a float64
peak, the sweep time the trial times imply, and the peak device memory.

    python -m benchmarks.benchmark_stages --preset paper [--baseline REV]
        [--primitives fit,align,insertion] [--stages [gp_fit,policy_opt,episode,episodes]]
        [--row-buckets N] [--rows R] [--out stages.json]

``--rows R`` times a trial whose buffers hold R rows: with row buckets
(``--row-buckets N``, default the preset's) the planning stages of the
smallest bucket that holds R, as the sweep runs them; the FLOP counts are
then those of the bucket's rows.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import functools
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

if not os.path.exists("/dev/nvidia0") and "xla_cpu_multi_thread_eigen" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()

if any(a.startswith("--baseline") for a in sys.argv[1:]):
    # the baseline runs in a child process on the same GPU: neither may grab 75 % of it
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)


try:  # absent from the packages a --baseline run may time
    from softpeg_jax.gp import pair_sums  # noqa: E402
except ImportError:
    pair_sums = None
from softpeg_jax.sweep import PRESETS  # noqa: E402
from softpeg_jax.sweep.programs import PrimitivePrograms, session_keys, sweep_env  # noqa: E402
from softpeg_jax.envs import default_params  # noqa: E402
from benchmarks.flop_floor import gp_fit_flops, rollout_vg_flops  # noqa: E402


def _time(fn, args, reps, what="", **kwargs):
    """(median seconds, compile seconds, output) of ``fn(*args, **kwargs)``; ``fn`` jitted or
    not (``kwargs``: for a LearnPipeline's call only).
    Prints the compile time as soon as it is known (a run cut off by a time limit
    still tells where its time went)."""
    t0 = time.perf_counter()
    lowered = (fn if hasattr(fn, "lower") else jax.jit(fn)).lower(*args)
    if hasattr(lowered, "stages"):  # a LearnPipeline: its stages compile side by side, as in the sweep
        from softpeg_jax.sweep import default_compile_workers  # absent in older revisions

        with concurrent.futures.ThreadPoolExecutor(default_compile_workers()) as pool:
            compiled = lowered.compile(pool)
    else:
        compiled = lowered.compile()
    compile_s = time.perf_counter() - t0
    if what:
        print(f"  ({what}: compiled in {compile_s:.1f} s)", flush=True)
    out = jax.block_until_ready(compiled(*args, **kwargs))
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args, **kwargs))
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), compile_s, out


def trial_flops(trainer, sweep, rows=None) -> float:
    """FLOPs of one learning trial of one session as implemented (N = ``rows``, default the capacity)."""
    c = trainer.config
    D, F = len(c.dims.state_idx), len(c.dims.action_idx)
    n = c.capacity if rows is None else rows
    return (gp_fit_flops(n, D + F, D, sweep.train.gp.n_steps, sweep.train.gp.n_restarts)
            + sweep.train.opt.n_steps * sweep.train.opt.n_restarts * rollout_vg_flops(n, D, F, sweep.train.n_basis, c.T))


def stage_programs(trainer, rows=None):
    """Vmapped stage functions of one variant: the calls ``learn_trial`` makes
    (the GP fit on the buffer's first ``rows`` rows if given).

    ``None`` for a package revision whose ``Trainer`` does not expose its stages
    (before ``fit_dynamics``/``improve_policy`` existed).
    """
    if not hasattr(trainer, "fit_dynamics"):
        return None

    def episode(s, env_params):
        return trainer.runs.run_policy(s.policy, env_params, s.key)[1]

    fit = trainer.stages.fit_dynamics if rows is None else functools.partial(trainer.stages.fit_dynamics, rows=rows)
    return (jax.vmap(fit), jax.vmap(lambda s, m: trainer.stages.improve_policy(s, m)[0]),
            jax.vmap(episode, in_axes=(0, None)))


def joint_episode_program(progs):
    """Every variant's episodes through one batched MJX step, as the learn program runs
    them (``run_episodes`` on each variant's ``episode_group``; the sessions' current
    policies, keys split as ``plan_trial`` splits them). ``None`` for a package
    revision without ``episode_group``."""
    if not all(hasattr(t, "episode_group") for t in progs.trainers.values()):
        return None
    from softpeg_jax.trainer.episodes import run_episodes

    def episodes(sessions, env_params):
        groups = []
        for v, t in progs.trainers.items():
            s = sessions[v]
            keys = jax.vmap(lambda k: jax.random.split(k, 5))(s.key)  # (B, 5, ...)
            groups.append(t.runs.episode_group(keys[:, 3], keys[:, 4], (), s.policy))
        return [ep[1] for ep in run_episodes(next(iter(progs.trainers.values())).env, env_params, groups)]

    return episodes


STAGES = ("gp_fit", "policy_opt", "episode", "episodes")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=tuple(PRESETS), default="paper")
    ap.add_argument("--seeds", type=int, default=None, help="sessions per variant (default: the preset's)")
    ap.add_argument("--primitives", default="fit,align,insertion")
    ap.add_argument("--baseline", default=None, metavar="REV",
                    help="also time the package at git revision REV, or in directory REV holding an old "
                         "softpeg_jax/ (subprocess, same arguments)")
    ap.add_argument("--label", default="current", help=argparse.SUPPRESS)
    ap.add_argument("--pair-impl", choices=("xla", "pallas", "interpret"), default=None,
                    help="pair_sums.PAIR_IMPL: the N×N pair sums of moment matching (default: pallas on GPU, xla on CPU)")
    ap.add_argument("--stages", nargs="?", const=",".join(STAGES), default="",
                    help="also time stages alone: a comma list of " + ", ".join(STAGES) + " (default all; "
                         "'episodes' = every variant's episodes on one batched MJX step, as in the "
                         "learn program)")
    ap.add_argument("--row-buckets", type=int, default=None, metavar="N",
                    help="SweepConfig.row_buckets (default: the preset's)")
    ap.add_argument("--rows", type=int, default=None, metavar="R",
                    help="time a trial with R rows filled: the planning stages of the bucket that holds "
                         "them (default: the full capacity)")
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--peak-tflops", type=float, default=67.0, help="float64 peak for the fraction")
    ap.add_argument("--out", default=None, help="write the rows as JSON")
    a = ap.parse_args(argv)
    sweep = PRESETS[a.preset]
    if a.seeds:
        sweep = sweep.__class__(**{**sweep.__dict__, "n_seeds": a.seeds})
    if a.row_buckets is not None:
        if a.row_buckets < 1:
            ap.error(f"--row-buckets must be >= 1, got {a.row_buckets}")
        sweep = dataclasses.replace(sweep, row_buckets=a.row_buckets)
    if a.rows is not None and a.rows < 1:
        ap.error(f"--rows must be >= 1, got {a.rows}")
    prims = [p.strip() for p in a.primitives.split(",") if p.strip()]
    stages_wanted = [x.strip() for x in a.stages.split(",") if x.strip()]
    for x in stages_wanted:
        if x not in STAGES:
            ap.error(f"unknown stage {x!r}; expected some of {','.join(STAGES)}")
    for p in prims:
        if p not in sweep.primitives:
            ap.error(f"unknown primitive {p!r}; expected some of {','.join(sweep.primitives)}")
    if a.pair_impl is not None:
        pair_sums.PAIR_IMPL = a.pair_impl
        a.label += f" pairs {a.pair_impl}"
    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({dev.platform}), jax {jax.__version__}, python "
          f"{platform.python_version()}, XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}; preset "
          f"{a.preset}: {sweep.n_seeds} seeds x {len(sweep.variants)} variants, gp "
          f"{sweep.train.gp.n_restarts}x{sweep.train.gp.n_steps}, opt {sweep.train.opt.n_restarts}x{sweep.train.opt.n_steps}, float64",
          flush=True)
    env_params = default_params()
    import softpeg_jax

    print(f"package: {os.path.dirname(softpeg_jax.__file__)} (label {a.label!r})", flush=True)
    rows = []
    for version in (a.label,):
        for pi, prim in enumerate(prims):
            progs = PrimitivePrograms(sweep, prim, sweep_env(sweep))
            keys = session_keys(sweep, pi)
            prev = {v: () for v in sweep.variants}
            t0 = time.perf_counter()
            sessions = {v: o[0] for v, o in progs.init(keys, env_params, prev).items()}
            jax.block_until_ready(sessions)
            print(f"  ({prim}: random trials, compilation included, {time.perf_counter() - t0:.1f} s)",
                  flush=True)
            # the sweep's own jitted program (same HLO: a persistent compilation cache
            # filled here serves `softpeg sweep --single-device`)
            bucket = getattr(progs.learn, "suffix", lambda r: "")(a.rows)  # "@r" or "" (full capacity)
            rows_used = int(bucket[1:]) if bucket else None
            if a.rows is not None:
                print(f"  ({prim}: {a.rows} rows filled: stages {'gp:v' + bucket} and {'policy:v' + bucket})",
                      flush=True)
            t, c, _ = _time(progs.learn, (sessions, env_params, prev), a.reps, f"{prim} learn",
                            **({} if a.rows is None else {"rows": a.rows}))
            flops = sum(trial_flops(tr, sweep, rows_used) for tr in progs.trainers.values()) * sweep.n_seeds
            row = dict(version=version, primitive=prim, stage="learn", variant="all", time_s=t,
                       compile_s=c, flops=flops)
            rows.append(row)
            _print(row, a.peak_tflops)
            per_variant = set(stages_wanted) - {"episodes"}
            for v, tr in (progs.trainers.items() if per_variant else ()):
                stages = stage_programs(tr, rows_used)
                if stages is None:
                    print(f"{a.label}: this revision does not expose the stages; learn row only")
                    break
                gp, opt, ep = stages
                s = sessions[v]
                cfg = tr.config
                D, F = len(cfg.dims.state_idx), len(cfg.dims.action_idx)
                timed = []
                if "gp_fit" in stages_wanted or "policy_opt" in stages_wanted:
                    t1, c1, model = _time(gp, (s,), a.reps)
                    n_rows = rows_used or cfg.capacity
                    f_gp = gp_fit_flops(n_rows, D + F, D, sweep.train.gp.n_steps, sweep.train.gp.n_restarts)
                    if "gp_fit" in stages_wanted:
                        timed.append(("gp_fit", t1, c1, f_gp))
                if "policy_opt" in stages_wanted:
                    f_opt = sweep.train.opt.n_steps * sweep.train.opt.n_restarts * rollout_vg_flops(
                        rows_used or cfg.capacity, D, F, sweep.train.n_basis, cfg.T)
                    t2, c2, _ = _time(opt, (s, model), a.reps)
                    timed.append(("policy_opt", t2, c2, f_opt))
                if "episode" in stages_wanted:
                    t3, c3, _ = _time(ep, (s, env_params), a.reps)
                    timed.append(("episode", t3, c3, 0.0))
                for name, tt, cc, ff in timed:
                    row = dict(version=version, primitive=prim, stage=name, variant=v, time_s=tt,
                               compile_s=cc, flops=ff * sweep.n_seeds)
                    rows.append(row)
                    _print(row, a.peak_tflops)
            if "episodes" in stages_wanted:
                joint = joint_episode_program(progs)
                if joint is None:
                    print(f"{a.label}: this revision has no episode groups; no joint episode row")
                else:
                    t4, c4, _ = _time(joint, (sessions, env_params), a.reps)
                    row = dict(version=version, primitive=prim, stage="episodes", variant="all",
                               time_s=t4, compile_s=c4, flops=0.0)
                    rows.append(row)
                    _print(row, a.peak_tflops)
                    share = t4 / t
                    print(f"  ({prim}: the joint episodes are {share:.0%} of a learn trial)", flush=True)
    stats = getattr(dev, "memory_stats", lambda: None)() or {}
    if stats:
        print(f"peak device memory: {stats.get('peak_bytes_in_use', 0) / 2**30:.2f} GiB "
              f"of {stats.get('bytes_limit', 0) / 2**30:.1f} GiB")
    if a.baseline:
        rows += _baseline_rows(a.baseline, argv if argv is not None else sys.argv[1:])
    _summary(rows, sweep, prims)
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(dict(device=dev.device_kind, jax=jax.__version__, preset=a.preset,
                           n_seeds=sweep.n_seeds, rows=rows, memory=stats), fh, indent=2)
    return 0


def _baseline_rows(rev: str, argv) -> list:
    """Run this script against the package at git revision ``rev`` (a worktree) and
    return its rows, labelled ``before <rev>``. ``rev`` may also be a directory that
    holds the old ``softpeg_jax/`` (e.g. ``git archive REV softpeg_jax | tar -x -C DIR``,
    for machines without the git history)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    if os.path.isdir(os.path.join(rev, "softpeg_jax")):
        tree = os.path.abspath(rev)
        rev = os.path.basename(tree.rstrip(os.sep))
    else:
        tree = os.path.join(tempfile.gettempdir(), f"softpeg_baseline_{rev}")
    if not os.path.isdir(tree):
        subprocess.run(["git", "-C", root, "worktree", "add", "--detach", tree, rev], check=True,
                       stdout=subprocess.DEVNULL)
    out = os.path.join(tree, "baseline_rows.json")
    skip = {"--baseline", "--out", "--label"}
    args, it = [], iter(argv)
    for x in it:
        if x in skip:
            next(it, None)
        elif not any(x.startswith(k + "=") for k in skip):
            args.append(x)
    env = dict(os.environ, PYTHONPATH=tree + os.pathsep + os.environ.get("PYTHONPATH", ""))
    print(f"\n--- baseline {rev}: {tree}", flush=True)
    subprocess.run([sys.executable, os.path.abspath(__file__), *args, "--label", f"before {rev}",
                    "--out", out], check=True, env=env, cwd=tree)
    with open(out) as fh:
        return json.load(fh)["rows"]


def _summary(rows, sweep, prims) -> None:
    learn = {(r["version"], r["primitive"]): r["time_s"] for r in rows if r["stage"] == "learn"}
    labels = list(dict.fromkeys(r["version"] for r in rows))
    print("\nimplied sweep learning time (n_learning_trials x learn), excluding random trials, "
          "evaluation and compilation:")
    for lab in labels:
        tot = sum(sweep.n_learning_trials * t for (vv, _), t in learn.items() if vv == lab)
        print(f"  {lab}: {tot:.1f} s")
    if len(labels) == 2:
        for prim in prims:
            b, f = learn.get((labels[1], prim)), learn.get((labels[0], prim))
            if b and f:
                print(f"  speed-up {prim} ({labels[0]} vs {labels[1]}): {b / f:.2f}x")


def _print(row, peak):
    rate = row["flops"] / row["time_s"] / 1e12 if row["flops"] else 0.0
    frac = f"{rate / peak:6.1%}" if rate else "     -"
    print(f"{row['version']:<14} {row['primitive']:<9} {row['stage']:<10} {row['variant']:<4} "
          f"{row['time_s'] * 1e3:9.1f} ms  compile {row['compile_s']:6.1f} s  "
          f"{row['flops'] / 1e9:9.1f} GFLOP  {rate:7.3f} TFLOP/s  {frac} of peak", flush=True)


if __name__ == "__main__":
    sys.exit(main())
