"""``softpeg sweep``: the Fig. 4 comparison (low vs full dimensional PILCO)."""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import sys

from softpeg_jax.design_grid import DESIGN_PARAMS, parse_randomise, parse_vary
from softpeg_jax.names import LEARNED, VARIANTS

# the presets of softpeg_jax.sweep_config.PRESETS (named here: the parser imports no JAX)
PRESET_NAMES = ("quick", "paper", "robot")


def choice_list(choices: tuple[str, ...]):
    """argparse type: a comma-separated, non-empty subset of ``choices``."""
    def parse(text: str) -> tuple[str, ...]:
        items = tuple(t.strip() for t in text.split(",") if t.strip())
        bad = [t for t in items if t not in choices]
        if not items or bad:
            raise argparse.ArgumentTypeError(
                f"expected a comma-separated subset of {','.join(choices)}, got {text!r}")
        return items

    return parse


def add_parser(sub: argparse._SubParsersAction) -> None:
    from softpeg_jax.cli import positive_int

    p = sub.add_parser("sweep", help="train all seeds x variants and write the Fig. 4 plot and table")
    p.add_argument("--preset", choices=PRESET_NAMES,
                   help="quick (default; minutes on a CPU), paper (Sec. V-A: 30 sessions, 2 + 20 trials, "
                        "20 Hz) or robot (Sec. V-B in simulation: 10 sessions, 1 + 5 trials, 5 Hz, "
                        "positions only, sequential)")
    p.add_argument("--out", required=True, help="run folder (new, or existing with --resume)")
    once = p.add_mutually_exclusive_group()
    once.add_argument("--resume", action="store_true", help="continue the run in --out")
    once.add_argument("--report", action="store_true",
                   help="no training: write results.json, table.md and fig4.png for the primitives "
                   "that the interrupted run in --out has finished (evaluates their policies)")
    p.add_argument("--seeds", type=positive_int, help="sessions per variant (overrides the preset)")
    p.add_argument("--trials", type=positive_int, help="learning trials (overrides the preset)")
    p.add_argument("--primitives", type=choice_list(LEARNED))
    p.add_argument("--variants", type=choice_list(VARIANTS))
    p.add_argument("--protocol", choices=("direct", "sequential"))
    p.add_argument("--master-seeds", type=seed_list, metavar="S1,S2,...",
                   help="master seeds, each with --seeds sessions per variant, all trained together "
                        "(default 0); the report tests the comparison within each seed too")
    p.add_argument("--checkpoint-every", type=int, help="trials between checkpoints (0: per primitive)")
    p.add_argument("--row-buckets", type=positive_int,
                   help="fit and optimise on the buffer's filled part, in this many steps of its capacity "
                        "(1: always all of it; paper preset: 2; results equal to rounding)")
    p.add_argument("--float32", action="store_true", help="run in float32 (default float64)")
    p.add_argument("--vary", action="append", type=vary_arg, metavar="NAME=V1,V2,...",
                   help="a design grid: train every cell of the Cartesian product of the --vary lists "
                        "(each with --seeds sessions per variant, all in one vectorised program); "
                        "NAME one of " + ", ".join(DESIGN_PARAMS) + " (SI units); repeat the flag "
                        "for each parameter; results.json gets a 'cells' list, table.md a section "
                        "per cell, design.png the heat maps; values outside the model's measured "
                        "stable range (docs/model.md) are refused")
    p.add_argument("--randomise", action="append", type=randomise_arg, metavar="NAME=LOW:HIGH",
                   help="domain randomisation: each session draws its own value of NAME uniformly from "
                        "[LOW, HIGH] (same names as --vary, not the same name as a --vary; repeat the "
                        "flag for each parameter); results.json gets 'session_params'")
    g = p.add_argument_group("scale-out (never changes the results)")
    g.add_argument("--coordinator", help="multi-process: coordinator HOST:PORT (process 0's); "
                   "or env JAX_COORDINATOR_ADDRESS")
    g.add_argument("--num-processes", type=positive_int, help="multi-process: number of processes "
                   "(or env JAX_NUM_PROCESSES)")
    g.add_argument("--process-id", type=int, help="multi-process: this process's index "
                   "(or env JAX_PROCESS_ID)")
    g.add_argument("--session-chunk", type=_chunk, default="auto",
                   help="sessions per device run at once: an int, 'auto' (from device memory; "
                   "no chunking where the backend reports no limit) or 'none' (default auto)")
    g.add_argument("--remat", action="store_true",
                   help="rematerialise the rollout in the policy gradient (less memory)")
    g.add_argument("--precompile", action="store_true",
                   help="compile the programs (each primitive's learn stages, which also run its "
                   "random trials, and the evaluation) ahead of time in background threads "
                   "while the earlier ones run")
    g.add_argument("--compile-workers", type=positive_int,
                   help="--precompile with this many compilations at once (default: half the cores, 1 to 6)")
    g.add_argument("--single-device", action="store_true",
                   help="do not shard sessions over devices (the pre-mesh code path)")


def seed_list(text: str) -> tuple[int, ...]:
    """argparse type: comma-separated master seeds, each in [0, 2**31), none repeated."""
    from softpeg_jax.cli import seed_int

    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list of seeds, got {text!r}")
    seeds = tuple(seed_int(t) for t in items)
    if len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"repeated master seed in {text!r}")
    return seeds


def _arg_type(parse):
    """An argparse type from a parser that raises ValueError (argparse's error, its text)."""
    def arg(text: str):
        try:
            return parse(text)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    arg.__doc__ = f"argparse type of :func:`softpeg_jax.design_grid.{parse.__name__}`."
    return arg


vary_arg = _arg_type(parse_vary)  # --vary NAME=V1,V2,... -> (NAME, (V1, V2, ...))
randomise_arg = _arg_type(parse_randomise)  # --randomise NAME=LOW:HIGH -> (NAME, (LOW, HIGH))


def _chunk(text: str):
    if text in ("auto", "none"):
        return None if text == "none" else "auto"
    try:
        c = int(text)
    except ValueError:
        c = 0
    if c < 1:
        raise argparse.ArgumentTypeError(f"expected a positive int, 'auto' or 'none', got {text!r}")
    return c


def _precompile(args: argparse.Namespace):
    """run_sweep's ``precompile``: False, True (default workers) or the number of workers."""
    workers = getattr(args, "compile_workers", None)
    return workers if workers is not None else getattr(args, "precompile", False)


def config_from_args(args: argparse.Namespace):
    from softpeg_jax.sweep import PRESETS

    cfg = PRESETS[args.preset or "quick"]
    overrides = {field: getattr(args, attr) for attr, field in _OVERRIDES}
    overrides["float64"] = False if args.float32 else None
    cfg = dataclasses.replace(cfg, **{k: v for k, v in overrides.items() if v is not None})
    knobs = {knob: getattr(args, attr) for attr, knob in _TRAINING_OVERRIDES}
    knobs = {k: v for k, v in knobs.items() if v is not None}
    return cfg.with_training(**knobs) if knobs else cfg


# the flags that override a preset's SweepConfig field: (args attribute, field)
_OVERRIDES = (("seeds", "n_seeds"), ("master_seeds", "seeds"), ("primitives", "primitives"),
              ("variants", "variants"), ("protocol", "protocol"), ("checkpoint_every", "checkpoint_every"),
              ("row_buckets", "row_buckets"), ("vary", "design"), ("randomise", "randomise"))
# the flags that override a preset's training settings: (args attribute, sweep_training knob)
_TRAINING_OVERRIDES = (("trials", "n_learning_trials"),)


def _config_flags(args: argparse.Namespace) -> list[tuple[str, object]]:
    """(flag, value) of the flags that configure a run (None/False: not given)."""
    return [("--preset", args.preset), ("--float32", args.float32)] + [
        ("--" + attr.replace("_", "-"), getattr(args, attr)) for attr, _ in _OVERRIDES + _TRAINING_OVERRIDES]


def run(args: argparse.Namespace) -> int:
    import jax

    jax.config.update("jax_enable_x64", not args.float32)
    from softpeg_jax import distributed as dist
    from softpeg_jax.checkpoint import CheckpointError, RunFolder
    from softpeg_jax.sweep_config import read_sweep_config
    from softpeg_jax.sweep import run_sweep
    from softpeg_jax.sweep import report

    if args.report:
        given = [flag for flag, value in _config_flags(args) if value is not None and value is not False]
        if given:  # they would be ignored: the report is of the run as it was configured
            print(f"softpeg sweep: error: --report takes its configuration from the run folder; "
                  f"drop {', '.join(given)}", file=sys.stderr)
            return 2
        try:
            from softpeg_jax.sweep import report_interrupted

            # the run's own precision (its config), whatever --float32 says
            cfg = read_sweep_config(RunFolder(args.out))
            jax.config.update("jax_enable_x64", cfg.float64)
            results = report_interrupted(args.out)
        except (ValueError, CheckpointError, OSError) as e:
            print(f"softpeg sweep: error: {e}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print(f"softpeg sweep: interrupted; the checkpoints in {args.out} are unchanged (its report "
                  "files may be partly rewritten: run --report again)", file=sys.stderr)
            return 130
        print(report.markdown_table(results))
        finished = results["partial"]["finished"] if "partial" in results else list(results["results"])
        print(f"wrote {args.out}/results.json, table.md, fig4.png{_design_files(results)} "
              f"(finished primitives: {','.join(finished)})")
        return 0
    precompile = _precompile(args)
    try:
        dist.initialize(getattr(args, "coordinator", None), getattr(args, "num_processes", None),
                        getattr(args, "process_id", None))
        parallel = None if getattr(args, "single_device", False) else dist.Parallel(
            session_chunk=getattr(args, "session_chunk", "auto"), remat=getattr(args, "remat", False))
        cfg = config_from_args(args)
        results = run_sweep(cfg, args.out, resume=args.resume, parallel=parallel,
                            precompile=precompile)
    except (ValueError, CheckpointError, OSError) as e:
        print(f"softpeg sweep: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"softpeg sweep: interrupted; the checkpoints in {args.out} are kept: continue with "
              f"`softpeg sweep --out {shlex.quote(args.out)} --resume` (the same flags), or write a table "
              "of the finished primitives with --report", file=sys.stderr)
        return 130
    if not dist.is_main_process():
        return 0
    print(report.markdown_table(results))
    print(f"wrote {args.out}/results.json, table.md, fig4.png{_design_files(results)}")
    return 0


def _design_files(results: dict) -> str:
    """The design grid's output files in the "wrote ..." line (none without a grid)."""
    return ", design.png" if results.get("cells") else ""
