"""``softpeg scripted``: the hand-written reference controller over randomised resets."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    from softpeg_jax.cli import nonnegative_float, positive_int, seed_int

    p = sub.add_parser(
        "scripted",
        help="run the scripted reference controller (no learning) over randomised resets",
    )
    p.add_argument("--episodes", type=positive_int, default=200,
                   help="randomised resets, all run in one vmapped call")
    p.add_argument("--seed", type=seed_int, default=0, help="PRNG seed of the resets and the jitter")
    p.add_argument(
        "--jitter-mm", type=nonnegative_float, default=3.0, help="hole position jitter, uniform +- (mm)"
    )


def run(args: argparse.Namespace) -> int:
    """``softpeg scripted --episodes N --seed S --jitter-mm J``; last line success_rate=<x>."""
    import time

    import jax
    import jax.numpy as jnp
    import numpy as np

    from softpeg_jax.envs import ORDER, make_peg_env, summarise_graph
    from softpeg_jax.envs.scripted import run_scripted

    n = int(args.episodes)
    print(f"scripted skill graph: episodes={n} seed={args.seed} hole jitter=+-{args.jitter_mm} mm "
          f"device={jax.devices()[0].device_kind} dtype={jnp.zeros(()).dtype}", flush=True)
    t0 = time.time()
    ok, res = run_scripted(jax.random.PRNGKey(int(args.seed)), n, float(args.jitter_mm) * 1e-3, return_result=True)
    ok = np.asarray(ok)
    dt = time.time() - t0
    att = np.asarray(res.attempts)
    ever = np.asarray(res.stage_success)
    for i, name in enumerate(ORDER):
        print(f"  {name:9s} reached in {ever[:, i].mean():6.1%} of episodes")
    print(f"  first-attempt success {np.mean(ok & (att == 1)):.3f}, mean attempts {att.mean():.2f}")
    summ = summarise_graph(res, make_peg_env().config.dt)
    lo, hi = summ["ci95"]
    t_ins = summ["time_to_insertion_s"]
    print(f"  inserted {summ['inserted']}/{summ['runs']} (95 % Wilson {lo:.3f}-{hi:.3f}); time to insertion "
          f"{'-' if t_ins is None else f'{t_ins:.2f} s'} (mean of the inserted runs)")
    print(f"  final z (mm): mean {1e3 * np.asarray(res.final_obs)[:, 1].mean():.2f}; wall {dt:.1f} s")
    print(f"success_rate={ok.mean():.4f}", flush=True)
    return 0
