"""How small a hole clearance the MJX contact handles: the scripted skill graph
over clearances, and insertion against the tilt it starts from.

Table 1: for each clearance (``--clearances``, mm), the scripted skill graph
(designed controllers, 3 attempts) over ``--runs`` resets with the hole
jittered by ±3 mm, all in one jitted call at ``--hz``: runs inserted,
inserted at the first try, per-node finishes / entries, and the mean final
tip height (mm; the bottom is −15, insertion succeeds within 1 mm of it).

Table 2 (``--tilts``): at the default clearance, the scripted insertion
(push down at 30 mm/s, centre y with gain 2 /s) from insertion's direct
placement with the tilt set to each value (rad): the settled start tilt,
where the tip ends, and whether insertion succeeded (a peg tilted too far
jams on the slot's walls).

With ``--stiffness``, table 1 is over the wrist's rotational stiffness
(``--rot``, N·m/rad) and then its y/z stiffness (``--lin``, N/m) at the
default clearance, and table 2 is skipped: the measured ranges of
``softpeg_jax.design_grid.MEASURED_LIMITS`` (docs/model.md "Measured limits").

    python -m benchmarks.clearance_limits [--hz 20] [--clearances 1,0.5,0.25,0.1,0.05,0.02]
    python -m benchmarks.clearance_limits --stiffness [--hz 5] [--rot 0.05,...,3.2] [--lin 250,...,4000]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def _floats(text: str, flag: str) -> list[float]:
    try:
        vals = [float(x) for x in text.split(",")]
    except ValueError:
        vals = []
    if not vals or not all(np.isfinite(v) for v in vals):
        raise SystemExit(f"{flag}: expected comma-separated numbers, got {text!r}")
    return vals


def graph_over(hz: float, name: str, values, runs: int) -> list[dict]:
    """The scripted skill graph at ``hz`` over design parameter ``name``
    (:data:`~softpeg_jax.design_grid.DESIGN_PARAMS`) set to each of ``values`` (SI),
    ``runs`` resets each (hole jittered ±3 mm), in one jitted call: a row per value
    with runs inserted, inserted at the first try, per-node entries / finishes and
    the mean final tip height (m)."""
    import jax
    import jax.numpy as jnp

    from softpeg_jax.design_grid import set_param
    from softpeg_jax.envs import default_params
    from softpeg_jax.envs.scripted import make_run_scripted
    from softpeg_jax.envs.skill_graph import graph_horizons
    from softpeg_jax.sweep_config import peg_config_at

    cfg = peg_config_at(hz)
    p = default_params(cfg)
    hole_y = jax.random.uniform(jax.random.PRNGKey(0), (runs,), p.hole_y.dtype, -0.003, 0.003)
    batch = [jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (runs,) + x.shape), set_param(p, name, v))
             .replace(hole_y=hole_y) for v in values]
    params = jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *batch)
    horizons = graph_horizons(hz, None if hz == 20.0 else (10, 10, 15))
    run = make_run_scripted(cfg, 3, horizons)
    res = run(params, jax.random.split(jax.random.PRNGKey(1), runs * len(values)))
    k = len(values)
    ins = np.asarray(res.inserted).reshape(k, runs)
    att = np.asarray(res.attempts).reshape(k, runs)
    ent = np.asarray(res.stage_attempts).reshape(k, runs, -1).sum(1)
    fin = np.asarray(res.stage_finishes).reshape(k, runs, -1).sum(1)
    z = np.asarray(res.final_obs).reshape(k, runs, 6)[..., 1]
    return [dict(value=v, inserted=int(ins[i].sum()), first=int((ins[i] & (att[i] == 1)).sum()),
                 entries=ent[i].tolist(), finishes=fin[i].tolist(), final_z=float(z[i].mean()))
            for i, v in enumerate(values)]


def print_graph_table(hz: float, name: str, rows, runs: int, scale: float, unit: str, seconds: float) -> None:
    """One markdown table of :func:`graph_over`'s rows, the values shown times ``scale`` in ``unit``."""
    print(f"\nscripted skill graph at {hz:g} Hz over {name}, {runs} runs each, hole jitter ±3 mm ({seconds:.0f} s)")
    print(f"| {name} {unit} | inserted | first try | finishes / entries (approach, contact, fit, align, "
          "insertion) | mean final z mm |")
    print("|---|---|---|---|---|")
    for r in rows:
        fe = ", ".join(f"{f}/{e}" for f, e in zip(r["finishes"], r["entries"]))
        print(f"| {r['value'] * scale:g} | {r['inserted']}/{runs} | {r['first']}/{runs} | {fe} | "
              f"{r['final_z'] * 1e3:.2f} |")


def insertion_over_tilts(tilts) -> list[dict]:
    import jax
    import jax.numpy as jnp

    from softpeg_jax.envs import PRIMITIVES, default_params, make_peg_env
    from softpeg_jax.envs import primitives as P
    from softpeg_jax.envs.model import MODE_SOFT
    from softpeg_jax.envs.scripted import SCRIPTED

    env = make_peg_env()
    p = default_params()
    spec = PRIMITIVES["insertion"]

    def one(alpha):
        x = jnp.asarray(spec.place_mean).at[4].set(alpha)
        st = env.settle(env.place(env.qpos_for_tip(p, x[:2], x[2:]), MODE_SOFT), p)
        start = env.observe(st, p)
        _, obs, _ = env.run_primitive(st, p, "insertion", SCRIPTED["insertion"])
        return start, obs[-1]

    start, end = jax.jit(jax.vmap(one))(jnp.asarray(tilts))
    ok = np.asarray(P.success(spec, end))
    return [dict(tilt=t, start_alpha=float(s[2]), end_z=float(e[1]), success=bool(k))
            for t, s, e, k in zip(tilts, np.asarray(start), np.asarray(end), ok)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hz", type=float, default=20.0, help="control rate, Hz")
    ap.add_argument("--clearances", default="1,0.5,0.25,0.1,0.05,0.02", help="mm, comma-separated")
    ap.add_argument("--runs", type=int, default=16, help="scripted graph runs per clearance")
    ap.add_argument("--tilts", default="-0.045,-0.035,-0.03,-0.025,-0.02,-0.01,0,0.02",
                    help="insertion start tilts, rad (empty: skip table 2)")
    ap.add_argument("--stiffness", action="store_true",
                    help="tables over the wrist's stiffness (--rot, --lin) at the default clearance instead")
    ap.add_argument("--rot", default="0.05,0.1,0.2,0.4,0.8,1.6,3.2", help="rotational stiffness, N·m/rad")
    ap.add_argument("--lin", default="250,500,1000,2000,4000", help="y/z stiffness, N/m")
    args = ap.parse_args(argv)
    if not (np.isfinite(args.hz) and args.hz > 0):
        raise SystemExit(f"--hz: expected a rate > 0, got {args.hz}")
    if args.runs < 1:
        raise SystemExit("--runs: expected at least 1")
    clearances = _floats(args.clearances, "--clearances")
    if min(clearances) <= 0:
        raise SystemExit("--clearances: every clearance must be > 0 mm")
    import jax

    jax.config.update("jax_enable_x64", True)
    tables = [("clearance", clearances, 1e-3, "mm")]
    if args.stiffness:
        tables = [("wrist_rot_stiffness", _floats(args.rot, "--rot"), 1.0, "N·m/rad"),
                  ("wrist_lin_stiffness", _floats(args.lin, "--lin"), 1.0, "N/m")]
    for name, values, scale, unit in tables:
        t0 = time.time()
        rows = graph_over(args.hz, name, [v * scale for v in values], args.runs)
        print_graph_table(args.hz, name, rows, args.runs, 1.0 / scale, unit, time.time() - t0)
        sys.stdout.flush()
    if args.tilts.strip() and not args.stiffness:
        print("\nscripted insertion from insertion's direct placement with the tilt set (default clearance)")
        print("| placed tilt rad | settled start tilt rad | end z mm | success |")
        print("|---|---|---|---|")
        for r in insertion_over_tilts(_floats(args.tilts, "--tilts")):
            print(f"| {r['tilt']:+.3f} | {r['start_alpha']:+.4f} | {r['end_z'] * 1e3:.2f} | {r['success']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
