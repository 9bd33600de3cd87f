"""Insertion under constant commands: from insertion's direct starts, a constant
(ẏ_d, ż_d) for insertion's horizon, with the primitives' stop rule; prints, for
each pair, the fraction of starts that meet insertion's success condition at T
and the mean final depth z. Sideways pushes tilt the peg in the slot and jam
it; slow descents do not reach the bottom within T.

    python -m benchmarks.insertion_push [--lateral -10,-5,0,5,10] [--down 30,40]
        [--starts 8] [--hz 20] [--horizon T]

``--hz 5 --horizon 15`` is the robot preset's insertion.
"""

from __future__ import annotations

import argparse
import math
import sys


def _floats(text: str, flag: str) -> list[float]:
    try:
        vals = [float(x) for x in text.split(",")]
    except ValueError:
        raise SystemExit(f"{flag} takes comma-separated numbers (mm/s), got {text!r}") from None
    if not all(math.isfinite(v) for v in vals):
        raise SystemExit(f"{flag} must be finite, got {text!r}")
    return vals


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--lateral", default="-20,-10,-5,0,5,10,20", help="ẏ_d values, mm/s")
    ap.add_argument("--down", default="20,30,40", help="descent speeds |ż_d|, mm/s (commanded downwards)")
    ap.add_argument("--starts", type=int, default=8, help="direct starts per pair")
    ap.add_argument("--hz", type=float, default=20.0, help="control rate, Hz")
    ap.add_argument("--horizon", type=int, default=None, help="control steps (default insertion's)")
    args = ap.parse_args(argv)
    lateral = _floats(args.lateral, "--lateral")
    down = _floats(args.down, "--down")
    if args.starts < 1:
        raise SystemExit(f"--starts must be >= 1, got {args.starts}")
    if args.horizon is not None and args.horizon < 1:
        raise SystemExit(f"--horizon must be >= 1, got {args.horizon}")
    from softpeg_jax.envs import PRIMITIVES, default_params, make_peg_env
    from softpeg_jax.envs.primitives import success
    from softpeg_jax.sweep_config import peg_config_at

    try:
        config = peg_config_at(args.hz)
    except ValueError as e:
        raise SystemExit(f"--hz: {e}") from None
    lim = config.action_limit * 1e3
    if any(abs(v) > lim for v in lateral + down) or any(v <= 0 for v in down):
        raise SystemExit(f"--lateral must lie in [-{lim:g}, {lim:g}] and --down in (0, {lim:g}] mm/s "
                         f"(the arm's command limit)")
    import jax
    import jax.numpy as jnp
    import numpy as np

    spec = PRIMITIVES["insertion"]
    env = make_peg_env(config)
    p = default_params(config)
    T = spec.horizon if args.horizon is None else args.horizon
    keys = jax.random.split(jax.random.PRNGKey(0), args.starts)

    def run(key, u):
        st = env.reset_to(key, p, "insertion")
        _, obs, _ = env.run_primitive(st, p, "insertion", lambda o: u, horizon=T)
        return obs[-1]

    grid = jnp.asarray([[y * 1e-3, -z * 1e-3] for z in down for y in lateral])
    final = jax.jit(jax.vmap(lambda u: jax.vmap(lambda k: run(k, u))(keys)))(grid)
    ok = np.asarray(success(spec, final)).reshape(len(down), len(lateral), args.starts)
    depth = np.asarray(final[..., 1]).reshape(len(down), len(lateral), args.starts)
    print(f"insertion, {args.starts} direct starts, {T} steps at {args.hz:g} Hz; success |z + 15 mm| < 1 mm "
          f"at T; cells: successes, mean final z (mm)")
    print("| ż_d \\ ẏ_d | " + " | ".join(f"{y:+g} mm/s" for y in lateral) + " |")
    print("|---|" + "---|" * len(lateral))
    for i, z in enumerate(down):
        cells = [f"{ok[i, j].sum()}/{args.starts}, {depth[i, j].mean() * 1e3:+.1f}" for j in range(len(lateral))]
        print(f"| −{z:g} mm/s | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
