"""FLOP floor of a sweep: the arithmetic the moment-matching PILCO must do, counted.

Counts, for every primitive × variant × session × learning trial of a preset,
the floating-point work of the dominant terms as implemented in
``softpeg_jax.gp.moments`` and ``softpeg_jax.gp.regression``:

* rollout: per step, the GP's E×E second-moment blocks (each an N×N matrix
  built from N×D by D×N products: ~2·N²·D, plus ~6·N² for exponentials, the
  β_aᵀQβ_b and tr(iK Q) reductions), counted once per unordered pair a ≤ b,
  plus the RBF policy's (H basis functions) and the means/io (E·N·D²);
  ×3 for value-and-gradient (reverse mode), × T steps, × optimiser steps ×
  restarts;
* GP fit: per optimiser step, output and restart, the NLML and its analytic
  gradient: a Cholesky (N³/3), L⁻¹ (N³), K⁻¹ = L⁻ᵀL⁻¹ (2·N³) and the Gram
  matrix and ``(W ⊙ K)·X`` (~4·N²·D).

Data size grows trial by trial: N = (n_random + k − 1)·T rows at learning
trial k (the fit uses every transition recorded so far). Prints the totals
and the time the floor takes at a given float64 rate, and, with ``--run``, the
achieved fraction of a measured run folder.

    python -m benchmarks.flop_floor --preset paper [--tflops 67] [--run runs/paper]
"""

from __future__ import annotations

import argparse
import json
import os


def moments_flops(n: int, d: int, e: int) -> float:
    """One exact moment-matching call: N points, D inputs, E outputs."""
    pairs = e * (e + 1) / 2
    return pairs * (2.0 * n * n * d + 6.0 * n * n) + e * (n * d * d + 4.0 * n * d)


def rollout_vg_flops(n: int, d_state: int, f: int, h: int, horizon: int) -> float:
    """One value-and-gradient of J over a T-step rollout."""
    d_in = d_state + f
    step = moments_flops(n, d_in, d_state) + moments_flops(h, d_state, f)
    return 3.0 * horizon * step


def gp_fit_flops(n: int, d_in: int, e: int, steps: int, restarts: int) -> float:
    """The GP fit: per optimiser step, output and restart, one value and gradient of the
    NLML (analytic derivative): Cholesky n³/3, L⁻¹ n³, L⁻ᵀL⁻¹ 2n³, Gram and M·x 4n²d."""
    per = n**3 / 3.0 + n**3 + 2.0 * n**3 + 4.0 * n * n * d_in
    return e * restarts * steps * per


def sweep_flops(cfg) -> dict:
    """FLOPs per (primitive, variant) and in total for a SweepConfig."""
    from softpeg_jax.trainer.train import variant_dims
    from softpeg_jax.envs import PRIMITIVES

    out = {}
    total = 0.0
    for p in cfg.primitives:
        T = int(PRIMITIVES[p].horizon)
        for v in cfg.variants:
            dims = variant_dims(p, v)
            D, F = len(dims.state_idx), len(dims.action_idx)
            flops = 0.0
            for k in range(1, cfg.n_learning_trials + 1):
                n = (cfg.n_random_trials + k - 1) * T
                flops += gp_fit_flops(n, D + F, D, cfg.train.gp.n_steps, cfg.train.gp.n_restarts)
                flops += cfg.train.opt.n_steps * cfg.train.opt.n_restarts * rollout_vg_flops(n, D, F, cfg.train.n_basis, T)
            flops *= cfg.n_seeds
            out[f"{p}/{v}"] = flops
            total += flops
    out["total"] = total
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", choices=("quick", "paper"), default="paper")
    ap.add_argument("--tflops", type=float, default=67.0,
                    help="float64 rate for the floor, TFLOP/s (H100 SXM fp64 tensor core: 67)")
    ap.add_argument("--run", help="a finished run folder: compare with its measured learn time")
    args = ap.parse_args(argv)
    from softpeg_jax.sweep import PRESETS

    cfg = PRESETS[args.preset]
    counts = sweep_flops(cfg)
    rate = args.tflops * 1e12
    print(f"FLOP floor of preset {args.preset!r} ({cfg.n_seeds} seeds, {cfg.n_random_trials}+"
          f"{cfg.n_learning_trials} trials, gp {cfg.train.gp.n_restarts}x{cfg.train.gp.n_steps}, "
          f"opt {cfg.train.opt.n_restarts}x{cfg.train.opt.n_steps}):")
    print("| primitive/variant | TFLOP | floor at %.0f TFLOP/s [s] |" % args.tflops)
    print("|---|---|---|")
    for k, v in counts.items():
        print(f"| {k} | {v / 1e12:.2f} | {v / rate:.2f} |")
    if args.run:
        with open(os.path.join(args.run, "results.json")) as f:
            res = json.load(f)
        learn = sum(v for k, v in res.get("timing", {}).items() if k.endswith("/learn_s"))
        if learn > 0:
            print(f"measured learning time {learn:.1f} s on {res.get('device')}: achieved "
                  f"{counts['total'] / learn / 1e12:.2f} TFLOP/s = "
                  f"{counts['total'] / rate / learn:.1%} of the floor rate")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
