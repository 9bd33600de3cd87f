"""The direct starts of align and insertion: where a family of successful
predecessors leaves the peg (the numbers behind ``PrimitiveSpec.place_mean /
place_std`` and ``init_mean / init_std`` of align and insertion).

A learned fit does not end where the scripted one does: it arrives over the
hole at its own speed and stops when the peg is in (the stop rule), and the
wrist's wind-up, and so the tilt align starts from, grows with that speed.
So the direct start of align is measured over a *family* of fits: from
``--runs`` direct fit resets, a constant push at a speed drawn uniformly from
``--fit-speeds`` (mm/s; the range the learned fits command), stopping when
fit's done condition holds, for fit's horizon. The runs whose fit succeeded
are the align starts. Insertion's starts are the ends of a family of aligns
from those: ẏ = k α with k drawn from ``--align-gains`` (m/s/rad; the scripted
align is 0.2), stopping on align's done condition. Prints, for align and
insertion, the placement (tip_y, tip_z, wrist_dy, wrist_dz, alpha) mean and
std of the successful runs, then the start observation of ``env.reset_to`` with
the spec's placement (mean and std, 256 resets) beside the spec's init_mean /
init_std.

    python -m benchmarks.direct_starts [--hz 20] [--runs 256]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def _range(text: str, flag: str) -> tuple[float, float]:
    try:
        lo, hi = (float(x) for x in text.split(","))
    except ValueError:
        raise SystemExit(f"{flag}: expected LOW,HIGH, got {text!r}") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo <= hi):
        raise SystemExit(f"{flag}: expected 0 < LOW <= HIGH, got {text!r}")
    return lo, hi


def families(hz: float, runs: int, fit_speeds, align_gains, seed: int = 0) -> dict:
    """Placements and observations at the end of the fit and align families (host arrays)."""
    import jax
    import jax.numpy as jnp

    from softpeg_jax.envs import PRIMITIVES, default_params, make_peg_env
    from softpeg_jax.envs import primitives as P
    from softpeg_jax.envs.scripted import placement
    from softpeg_jax.sweep_config import peg_config_at

    env = make_peg_env(peg_config_at(hz))
    p = default_params(env.config)
    def one(key):
        k_reset, k_v, k_g = jax.random.split(key, 3)
        v = 1e-3 * jax.random.uniform(k_v, (), minval=fit_speeds[0], maxval=fit_speeds[1])
        g = jax.random.uniform(k_g, (), minval=align_gains[0], maxval=align_gains[1])
        st = env.reset_to(k_reset, p, "fit")
        st, obs_fit, _ = env.run_primitive(st, p, "fit", lambda o: jnp.stack([v + 0.0 * o[0], 0.0 * o[0]]))
        place_align = placement(env, st, p)
        st, obs_align, _ = env.run_primitive(st, p, "align", lambda o: jnp.stack([jnp.clip(g * o[2], -0.03, 0.03),
                                                                                 0.0 * o[0]]))
        return dict(place_align=place_align, fit_end=obs_fit[-1], place_ins=placement(env, st, p),
                    align_end=obs_align[-1])

    out = jax.jit(jax.vmap(one))(jax.random.split(jax.random.PRNGKey(seed), runs))
    out = {k: np.asarray(v) for k, v in out.items()}
    out["fit_ok"] = np.asarray(P.transition(PRIMITIVES["fit"], out["fit_end"])
                               & P.precondition(PRIMITIVES["align"], out["fit_end"]))
    out["align_ok"] = out["fit_ok"] & np.asarray(P.transition(PRIMITIVES["align"], out["align_end"])
                                                 & P.precondition(PRIMITIVES["insertion"], out["align_end"]))
    return out


def reset_statistics(hz: float, n: int = 256) -> dict:
    import jax

    from softpeg_jax.envs import LEARNED, default_params, make_peg_env
    from softpeg_jax.sweep_config import peg_config_at

    env = make_peg_env(peg_config_at(hz))
    p = default_params(env.config)

    def direct(k):
        ks = jax.random.split(k, 3)
        return {nm: env.observe(env.reset_to(kk, p, nm), p) for nm, kk in zip(LEARNED, ks)}

    o = jax.jit(jax.vmap(direct))(jax.random.split(jax.random.PRNGKey(7), n))
    return {k: np.asarray(v) for k, v in o.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hz", type=float, default=20.0, help="control rate, Hz")
    ap.add_argument("--runs", type=int, default=256, help="runs of each family")
    ap.add_argument("--fit-speeds", default="20,40", help="fit family's push speeds, mm/s (LOW,HIGH)")
    ap.add_argument("--align-gains", default="0.1,0.4", help="align family's gains, m/s/rad (LOW,HIGH)")
    args = ap.parse_args(argv)
    if args.runs < 2:
        raise SystemExit("--runs: expected at least 2")
    import jax

    jax.config.update("jax_enable_x64", True)
    from softpeg_jax.envs import LEARNED, PRIMITIVES

    fam = families(args.hz, args.runs, _range(args.fit_speeds, "--fit-speeds"),
                   _range(args.align_gains, "--align-gains"))
    np.set_printoptions(precision=5, suppress=True)
    for nm, key, ok in (("align", "place_align", "fit_ok"), ("insertion", "place_ins", "align_ok")):
        a = fam[key][fam[ok]]
        print(f"{nm}: {int(fam[ok].sum())}/{args.runs} predecessors succeeded; placement mean {a.mean(0)} "
              f"std {a.std(0)}")
    obs = reset_statistics(args.hz)
    for nm in LEARNED:
        b = obs[nm]
        print(f"{nm}: reset_to obs mean {b.mean(0)} std {b.std(0)}")
        print(f"{nm}: spec init_mean {np.asarray(PRIMITIVES[nm].init_mean)} init_std "
              f"{np.asarray(PRIMITIVES[nm].init_std)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
