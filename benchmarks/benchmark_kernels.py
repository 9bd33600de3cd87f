"""Benchmark of the PILCO kernels: rollout value-and-gradient and GP fitting.

Times (excluding compilation, reported separately) for

* one value-and-gradient of J(θ) over a T-step moment-matched rollout
  (RBF policy, sin saturation) w.r.t. the policy parameters, and
* one GP fit (fixed optimiser budget, all restarts and outputs),

for N training points, the low-dimensional system (3 GP inputs = 2 states +
1 action, E = 2 outputs) and the full system (8 inputs = 6 + 2, E = 6), for a
single session and a batch of sessions (vmap), in float64.

    python -m benchmarks.benchmark_kernels            # full table (GPU-sized)
    python -m benchmarks.benchmark_kernels --quick    # small smoke run
    python -m benchmarks.benchmark_kernels --out bench.json
    python -m benchmarks.benchmark_kernels --gp fitc --inducing 100 --sizes 200,400,800,1600

With ``--gp vfe|fitc`` the GP fit is the sparse one (M = ``--inducing``
inducing inputs drawn from the rows, O(N M²) a step instead of O(N³)) and
the rollout runs on the fitted sparse model, whose M rows replace the N
(:mod:`softpeg_jax.gp.sparse`): run the same sizes with ``--gp exact`` for
the comparison.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

# XLA:CPU's multi-threaded Eigen pool can wedge (all threads asleep inside
# block_until_ready) on vmapped while-loop graphs on small core counts; seen
# here with the vmapped GP fit (batch > 1). On machines without an NVIDIA
# device, use single-threaded Eigen unless --eigen-threads is given (set
# before jax starts). This made the hang rarer on the 2-core dev box but did
# not remove it: if a CPU run stalls, use --skip-fit or --batches 1.
if "--eigen-threads" not in sys.argv and not os.path.exists("/dev/nvidia0"):
    if "xla_cpu_multi_thread_eigen" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from softpeg_jax.gp import GPFitConfig, SparseGPConfig, make_gp_model, pair_sums  # noqa: E402
from softpeg_jax.gp.fit import fit_gp_core  # noqa: E402
from softpeg_jax.pilco.rollout import expected_return_core  # noqa: E402
from softpeg_jax.policy import PolicySpec, init_policy  # noqa: E402

DIMS = {"low": (2, 1), "full": (6, 2)}  # (state dim D, action dim F); GP inputs D+F, outputs D


def _session_data(rng, N, D, F):
    x = rng.normal(size=(N, D))
    u = rng.uniform(-1, 1, size=(N, F))
    A = np.eye(D) + 0.1 * rng.normal(size=(D, D))
    B = 0.1 * rng.normal(size=(D, F))
    dx = (x @ (A - np.eye(D)).T + u @ B.T) * 0.5 + 0.05 * np.sin(x) + 1e-3 * rng.normal(size=(N, D))
    return np.concatenate([x, u], 1), dx


def _problem(seed, N, D, F, batch, n_basis, fill=1.0):
    """``batch`` sessions of N rows, the first ``round(fill * N)`` of them in use
    (the rest masked, as in the sweep's buffer before its last trial)."""
    rng = np.random.default_rng(seed)
    in_use = np.arange(N) < round(fill * N)
    spec = PolicySpec(kind="rbf", state_dim=D, action_dim=F, n_basis=n_basis, u_max=(1.0,) * F, saturation="sin")
    m0 = jnp.zeros(D)
    s0 = 0.01 * jnp.eye(D)
    Xs, Ys, models, params = [], [], [], []
    for b in range(batch):
        X, Y = _session_data(rng, N, D, F)
        Xs.append(X)
        Ys.append(Y)
        ell = rng.uniform(1.0, 3.0, size=(D, D + F))
        models.append(make_gp_model(X, Y, in_use, ell, np.full(D, 0.1), np.full(D, 1e-4)))
        params.append(init_policy(jax.random.PRNGKey(seed * 1000 + b), spec, m0, s0 * 10))
    stack = lambda xs: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    return spec, m0, s0, jnp.stack(Xs), jnp.stack(Ys), stack(models), stack(params)


PROFILE_DIR = None  # --profile: trace the timed calls and print the top device ops


def _time(fn, args, reps):
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))  # warm-up
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        ts.append(time.perf_counter() - t0)
    if PROFILE_DIR:
        _profile(compiled, args, reps)
    return statistics.median(ts), compile_s


def _profile(compiled, args, reps, top=25):
    """Trace ``reps`` calls; print the ops (GPU kernels, or CPU thunks) by total time."""
    import collections
    import glob
    import gzip
    import tempfile

    out = tempfile.mkdtemp(dir=PROFILE_DIR)
    with jax.profiler.trace(out, create_perfetto_trace=True):
        for _ in range(reps):
            jax.block_until_ready(compiled(*args))
    (path,) = glob.glob(os.path.join(out, "**", "perfetto_trace.json.gz"), recursive=True)
    with gzip.open(path) as fh:
        data = json.load(fh)
    events = data["traceEvents"] if isinstance(data, dict) else data
    procs = {e["pid"]: e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"}
    gpu = {pid for pid, name in procs.items() if "GPU" in name or "gpu" in name}
    total, count = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X" and (e["pid"] in gpu if gpu else True):
            total[e["name"]] += e.get("dur", 0.0)
            count[e["name"]] += 1
    busy = sum(total.values())
    print(f"  profile ({'device' if gpu else 'host'} ops, {reps} calls, {busy / 1e3 / reps:.1f} ms busy per call, "
          f"{sum(count.values()) // reps} ops per call, {len(total)} distinct; {path}):")
    for name, us in total.most_common(top):
        print(f"    {us / 1e3 / reps:9.2f} ms/call {count[name] // reps:6d}x  {name[:110]}")


def rollout_vg(spec, m0, s0, horizon):
    """``vg(model, params) -> (J, dJ/dparams)``: the benchmarked value-and-gradient
    (target 0.5 and unit weights in every state dimension)."""
    target = jnp.ones(spec.state_dim) * 0.5
    weights = jnp.ones(spec.state_dim)

    def vg(model, p):
        return jax.value_and_grad(
            lambda q: expected_return_core(model, spec, q, m0, s0, horizon, target, weights))(p)

    return vg


def bench_rollout(spec, m0, s0, models, params, batch, horizon, reps):
    vg = rollout_vg(spec, m0, s0, horizon)
    if batch == 1:
        one = jax.tree_util.tree_map(lambda a: a[0], (models, params))
        return _time(vg, one, reps)
    return _time(jax.vmap(vg), (models, params), reps)


def sparse_models(X, Y, cfg):
    """The fitted sparse GPs of the sessions' data (X (B, N, D+F), Y (B, N, D)):
    the rollout's models when ``cfg.sparse`` is set (M rows each)."""
    keys = jax.random.split(jax.random.PRNGKey(1), X.shape[0])
    mask = jnp.ones(X.shape[:2], bool)
    fit = jax.jit(jax.vmap(lambda k, x, y, m: fit_gp_core(k, x, y, m, cfg)[0]))
    return jax.block_until_ready(fit(keys, X, Y, mask))


def bench_fit(X, Y, batch, cfg, reps):
    N = X.shape[1]
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    mask = jnp.ones((batch, N), bool)

    def fit(k, x, y, m):
        model, info = fit_gp_core(k, x, y, m, cfg)
        return model.beta, info.nlml

    if batch == 1:
        return _time(fit, (keys[0], X[0], Y[0], mask[0]), reps)
    return _time(jax.vmap(fit), (keys, X, Y, mask), reps)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small set: N=60, batches 1 and 4, short fits")
    ap.add_argument("--out", type=str, default=None, help="write the results as JSON")
    ap.add_argument("--sizes", type=str, default=None, help="comma list of N (default 60,180,330)")
    ap.add_argument("--batches", type=str, default=None, help="comma list of batch sizes (default 1,60)")
    ap.add_argument("--dims", type=str, default="low,full")
    ap.add_argument("--horizon", type=int, default=15)
    ap.add_argument("--n-basis", type=int, default=10)
    ap.add_argument("--fit-steps", type=int, default=None, help="GP optimiser iterations (default 100)")
    ap.add_argument("--fit-restarts", type=int, default=2)
    ap.add_argument("--reps", type=int, default=None)
    ap.add_argument("--fill", type=float, default=1.0,
                    help="fraction of the N rows in use in the rollout's GP, from the front (the sweep's "
                         "buffer is filled trial by trial; default 1)")
    ap.add_argument("--gp", choices=("exact", "vfe", "fitc"), default="exact",
                    help="dynamics GP: exact (N rows) or sparse with --inducing M inputs (default exact)")
    ap.add_argument("--inducing", type=int, default=100, metavar="M", help="inducing inputs of a sparse GP")
    ap.add_argument("--skip-fit", action="store_true")
    ap.add_argument("--skip-rollout", action="store_true")
    ap.add_argument("--pair-impl", choices=("xla", "pallas", "interpret"), default=None,
                    help="pair_sums.PAIR_IMPL: the N×N pair sums of moment matching (default: pallas on GPU, xla on CPU)")
    ap.add_argument("--block", type=int, default=None, metavar="B",
                    help="pair_sums.BLOCK: tile edge of the fused pair kernel (power of two; default 32)")
    ap.add_argument("--profile", default=None, metavar="DIR",
                    help="also trace the timed calls (jax.profiler, perfetto) into DIR and print the top ops")
    ap.add_argument("--eigen-threads", action="store_true",
                    help="keep XLA:CPU multi-threaded Eigen (default off on CPU-only hosts: it can deadlock)")
    a = ap.parse_args(argv)
    global PROFILE_DIR
    if a.profile:
        os.makedirs(a.profile, exist_ok=True)
        PROFILE_DIR = a.profile
    if a.pair_impl is not None:
        pair_sums.PAIR_IMPL = a.pair_impl
    if a.block is not None:
        if a.block < 16 or a.block & (a.block - 1):
            ap.error(f"--block must be a power of two >= 16, got {a.block}")
        pair_sums.BLOCK = a.block
    if not 0.0 < a.fill <= 1.0:
        ap.error(f"--fill must be in (0, 1], got {a.fill}")
    sizes = [int(s) for s in (a.sizes or ("60" if a.quick else "60,180,330")).split(",")]
    batches = [int(s) for s in (a.batches or ("1,4" if a.quick else "1,60")).split(",")]
    fit_steps = a.fit_steps if a.fit_steps is not None else (20 if a.quick else 100)
    reps = a.reps if a.reps is not None else (2 if a.quick else 3)
    if a.inducing < 1:
        ap.error(f"--inducing must be >= 1, got {a.inducing}")
    sparse = None if a.gp == "exact" else SparseGPConfig(a.gp, a.inducing)
    cfg = GPFitConfig(n_restarts=a.fit_restarts, n_steps=fit_steps, sparse=sparse)
    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({dev.platform}), jax {jax.__version__}, python {platform.python_version()}, "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}, pairs {pair_sums.pair_impl()} (N >= {pair_sums.FUSED_MIN_N}, tile {pair_sums.BLOCK}), float64, horizon {a.horizon}, H={a.n_basis}, rows in use {a.fill:g} N, fit: adam {fit_steps} steps x {a.fit_restarts} restarts, GP {a.gp}" + (f" (M = {a.inducing})" if sparse else ""))
    hdr = f"{'dims':<5} {'N':>4} {'batch':>5} | {'rollout v&g ms':>14} {'compile s':>9} | {'GP fit ms':>10} {'compile s':>9}"
    print(hdr)
    print("-" * len(hdr))
    rows = []
    for dims in a.dims.split(","):
        D, F = DIMS[dims]
        for N in sizes:
            for B in batches:
                spec, m0, s0, X, Y, models, params = _problem(N + B, N, D, F, B, a.n_basis, a.fill)
                row = dict(dims=dims, gp_inputs=D + F, outputs=D, N=N, batch=B, gp=a.gp,
                           inducing=a.inducing if sparse else None)
                if sparse is not None and not a.skip_rollout:
                    models = sparse_models(X, Y, cfg)
                if not a.skip_rollout:
                    t, c = bench_rollout(spec, m0, s0, models, params, B, a.horizon, reps)
                    row.update(rollout_vg_s=t, rollout_compile_s=c)
                if not a.skip_fit:
                    t, c = bench_fit(X, Y, B, cfg, reps)
                    row.update(fit_s=t, fit_compile_s=c)
                rows.append(row)
                f = lambda k: f"{row[k] * 1e3:14.1f}" if k in row else f"{'-':>14}"  # noqa: E731
                g = lambda k: f"{row[k]:9.2f}" if k in row else f"{'-':>9}"  # noqa: E731
                print(f"{dims:<5} {N:>4} {B:>5} | {f('rollout_vg_s')} {g('rollout_compile_s')} | "
                      f"{f('fit_s')[4:]} {g('fit_compile_s')}", flush=True)
    result = dict(device=dev.device_kind, platform=dev.platform, jax=jax.__version__, horizon=a.horizon, fill=a.fill,
                  n_basis=a.n_basis, gp=a.gp, inducing=a.inducing if sparse else None, fit_steps=fit_steps, fit_restarts=a.fit_restarts, reps=reps, rows=rows)
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(result, fh, indent=2)
        print(f"wrote {a.out}")
    return result


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
