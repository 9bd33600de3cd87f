"""``softpeg baseline``: brax PPO or SAC on one primitive, several seeds, one folder.

    softpeg baseline --algo {ppo,sac} --primitive fit --variant low --steps N --seeds K --out DIR

Writes into DIR::

    config.json       the BaselineConfig (written once; a second call with the same
                      folder must pass the same settings, and trains only the seeds
                      results.json lacks)
    results.json      {"config", "device", "runs": [curve per seed]} after each seed
    curves.png        success and error at the end of the episode against
                      environment steps (log axis) and against wall-clock
    checkpoints/seed_<s>/<step>/   brax's orbax checkpoints of the networks

Prints one line per evaluation (steps, steps/s, success, error). Light to
import: the work's imports are in :func:`run`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

CONFIG_FILE = "config.json"
RESULTS_FILE = "results.json"
PLOT_FILE = "curves.png"


def add_parser(sub: argparse._SubParsersAction) -> None:
    from softpeg_jax.baseline.train import ALGOS, REWARDS, START_MODES, VARIANTS, BaselineConfig
    from softpeg_jax.cli import DefaultsHelpFormatter, positive_int, positive_float
    from softpeg_jax.names import LEARNED

    d = BaselineConfig()
    p = sub.add_parser("baseline", help="model-free baseline (brax PPO or SAC) on one primitive",
                       formatter_class=DefaultsHelpFormatter)
    p.add_argument("--algo", choices=ALGOS, default=d.algo, help="brax.training agent")
    p.add_argument("--primitive", choices=LEARNED, default=d.primitive, help="learned primitive")
    p.add_argument("--variant", choices=VARIANTS, default=d.variant,
                   help="observation and action: the lower dimensional system or all dims")
    p.add_argument("--steps", type=positive_int, default=d.steps, help="environment steps per seed")
    p.add_argument("--seeds", type=positive_int, default=2, help="seeds 0..K-1, trained one after another")
    p.add_argument("--control-hz", type=positive_float, default=d.control_hz, help="control rate, Hz")
    p.add_argument("--num-envs", type=positive_int, default=d.num_envs, help="environments in parallel")
    p.add_argument("--num-evals", type=positive_int, default=d.num_evals,
                   help="evaluations per seed, the first before training (at least 2)")
    p.add_argument("--num-eval-envs", type=positive_int, default=d.num_eval_envs,
                   help="episodes per evaluation")
    p.add_argument("--learning-rate", type=positive_float, default=d.learning_rate, help="Adam step size")
    p.add_argument("--reward", choices=REWARDS, default=d.reward,
                   help="the paper's saturating reward, or it minus the scaled important-state error")
    p.add_argument("--start", choices=START_MODES, default=d.start,
                   help="episode start: the primitive's own distribution, or where --start-run's "
                        "learned earlier primitives leave the peg")
    p.add_argument("--start-run", metavar="RUN", help="softpeg sweep run folder for --start sequential")
    p.add_argument("--start-variant", choices=VARIANTS, default=d.start_variant,
                   help="the --start-run variant whose earlier primitives run first")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")


def _config(args):
    """The :class:`~softpeg_jax.baseline.train.BaselineConfig` of the flags."""
    from softpeg_jax.baseline.train import BaselineConfig

    return BaselineConfig(algo=args.algo, primitive=args.primitive, variant=args.variant, steps=args.steps,
                          control_hz=args.control_hz, num_envs=args.num_envs, num_evals=args.num_evals,
                          num_eval_envs=args.num_eval_envs, learning_rate=args.learning_rate,
                          reward=args.reward, start=args.start, start_variant=args.start_variant,
                          start_run=None if args.start_run is None else os.path.abspath(args.start_run))


def read_baseline_results(folder: str) -> dict:
    """``results.json`` of a ``softpeg baseline`` folder; ValueError naming the file if it
    is missing or not one."""
    from softpeg_jax.baseline.train import BaselineConfig

    path = os.path.join(folder, RESULTS_FILE)
    try:
        with open(path) as f:
            doc = json.load(f)
        BaselineConfig.from_json(doc["config"])
        for r in doc["runs"]:
            n = len(r["steps"])
            if n == 0 or any(len(r[k]) != n for k in ("wall_s", "success", "error", "reward")):
                raise ValueError(f"seed {r.get('seed')}'s curve lists differ in length or are empty")
    except FileNotFoundError:
        raise ValueError(f"{folder} has no {RESULTS_FILE}: not a finished softpeg baseline folder") from None
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path} is not a softpeg baseline results file: {e}") from e
    return doc


def _prepare_folder(out: str, config) -> list[dict]:
    """The runs already in ``out`` (its config must equal ``config``); writes config.json once."""
    from softpeg_jax.checkpoint import json_text
    from softpeg_jax.fileio import atomic_write_text

    os.makedirs(out, exist_ok=True)
    cfg_path = os.path.join(out, CONFIG_FILE)
    if os.path.exists(cfg_path):
        try:
            with open(cfg_path) as f:
                old = json.load(f)
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"{cfg_path} is not readable JSON: {e}") from e
        if old != config.to_json():
            diff = sorted(k for k in set(old) | set(config.to_json()) if old.get(k) != config.to_json().get(k))
            raise ValueError(f"{out} holds a baseline with other settings ({', '.join(diff)}); "
                             f"use another --out or the same flags")
    else:
        atomic_write_text(cfg_path, json_text(config.to_json()))
    if os.path.exists(os.path.join(out, RESULTS_FILE)):
        return read_baseline_results(out)["runs"]
    return []


def run(args: argparse.Namespace) -> int:
    """``softpeg baseline``: trains the seeds results.json lacks, writes results.json and curves.png."""
    import jax

    from softpeg_jax.baseline.plot import curves_png
    from softpeg_jax.baseline.train import make_env, train_baseline
    from softpeg_jax.checkpoint import CheckpointError, json_text
    from softpeg_jax.fileio import atomic_write_bytes, atomic_write_text
    from softpeg_jax.sweep.report import error_display

    try:
        config = _config(args)
        # once for every seed; a sequential start's run restores here, before the folder is written
        env = make_env(config)
        runs = _prepare_folder(args.out, config)
    except (ValueError, OSError, CheckpointError) as e:
        print(f"softpeg baseline: error: {e}", file=sys.stderr)
        return 2
    done = {r["seed"] for r in runs}
    scale, unit = error_display(config.primitive)
    device = jax.devices()[0].device_kind
    tag = f"{config.algo} {config.primitive}/{config.variant}"
    for seed in range(args.seeds):
        if seed in done:
            print(f"[{tag}] seed {seed} already in {args.out}/{RESULTS_FILE}")
            continue

        def show(row, seed=seed):
            print(f"[{tag} seed {seed}] steps {row['steps']:>8d}  {row['steps_per_s']:7.0f} steps/s  "
                  f"success {row['success']:.2f}  error {row['error'] * scale:.3g} {unit}  "
                  f"return {row['reward']:.2f}  ({row['wall_s']:.0f} s)", flush=True)

        ckpt = os.path.abspath(os.path.join(args.out, "checkpoints", f"seed_{seed}"))
        curve, _, _ = train_baseline(config, seed, checkpoint_dir=ckpt, progress=show, env=env)
        runs = sorted(runs + [curve.to_json()], key=lambda r: r["seed"])
        doc = {"config": config.to_json(), "device": device, "backend": jax.default_backend(), "runs": runs}
        atomic_write_text(os.path.join(args.out, RESULTS_FILE), json_text(doc))
    doc = read_baseline_results(args.out)
    atomic_write_bytes(os.path.join(args.out, PLOT_FILE), curves_png({os.path.basename(args.out.rstrip("/")) or tag: doc}))
    print(f"wrote {args.out}/{RESULTS_FILE}, {PLOT_FILE} and checkpoints/")
    return 0
