"""Two local processes (loopback coordinator, CPU) give the same sweep as one process.

    python -m benchmarks.two_process_check [--devices-per-process 2] [--seeds 3]

runs a tiny sweep (fit/low, 1 random + 1 learning trial) three ways:
  1. one process, one device, the plain (unsharded) code path;
  2. two processes x ``--devices-per-process`` fake CPU devices, coordinator
     127.0.0.1:<free port>, sessions sharded over the global mesh;
and checks that results.json of (2), written by process 0, equals (1).

``--worker`` runs one sweep process (used by this script and by
tests/test_distributed.py): ``--worker OUT MODE [--coordinator ... --num-processes
... --process-id ...] [--chunk C] [--remat] [--grid]`` with MODE ``single`` (no mesh)
or ``mesh``; ``--grid``: over the design grid :data:`GRID` (one set of model
parameters per session). Fake devices come from XLA_FLAGS set by the caller.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time

import numpy as np

# Fast-compiling XLA:CPU settings for these tiny checks (same for every run compared).
# Multi-threaded Eigen off (less pool contention between fake devices). NB: several fake CPU
# devices with >1 session each still deadlock in batched LAPACK kernels (jaxlib's
# ParallelBatchMap); these checks use <= 1 session per device or session_chunk=1.
FAST_XLA = ("--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true "
            "--xla_cpu_multi_thread_eigen=false")
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


#: the design grid of ``--grid``: two cells
GRID = (("wrist_rot_stiffness", (0.2, 0.8)),)


def tiny_config(n_seeds: int = 3, design: tuple = ()):
    from softpeg_jax.sweep import SweepConfig, sweep_training

    return SweepConfig(primitives=("fit",), variants=("low",), n_seeds=n_seeds, eval_runs=2, checkpoint_every=1,
        train=sweep_training(n_random_trials=1, n_learning_trials=1, n_basis=3, gp_restarts=1, gp_steps=8, opt_restarts=1, opt_steps=4),
        design=design)


def worker(argv) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("out")
    p.add_argument("mode", choices=("single", "mesh"))
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--coordinator")
    p.add_argument("--num-processes", type=int)
    p.add_argument("--process-id", type=int)
    p.add_argument("--chunk", type=int)
    p.add_argument("--remat", action="store_true")
    p.add_argument("--grid", action="store_true")
    a = p.parse_args(argv)
    import faulthandler
    import signal

    faulthandler.register(signal.SIGUSR1)  # `kill -USR1 <pid>` prints where a worker is
    import jax

    jax.config.update("jax_enable_x64", True)
    from softpeg_jax import distributed as dist
    from softpeg_jax.sweep import run_sweep

    dist.initialize(a.coordinator, a.num_processes, a.process_id)
    par = None if a.mode == "single" else dist.Parallel(session_chunk=a.chunk, remat=a.remat)
    t0 = time.perf_counter()
    try:
        res = run_sweep(tiny_config(a.seeds, GRID if a.grid else ()), a.out, parallel=par, progress=lambda s: None)
    except BaseException:
        import traceback

        traceback.print_exc()
        sys.stdout.flush()
        os._exit(1)  # a normal exit would wait for the peers at jax.distributed's shutdown barrier
    wall = time.perf_counter() - t0
    print(json.dumps({"process": jax.process_index(), "devices": jax.device_count(),
                      "local_devices": jax.local_device_count(), "wall_s": wall,
                      "parallel": res.get("parallel")}), flush=True)
    return 0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def spawn(args, n_devices: int, **popen) -> subprocess.Popen:
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={n_devices} {FAST_XLA}"
    env["JAX_PLATFORMS"] = "cpu"
    env.pop("JAX_COORDINATOR_ADDRESS", None)
    env.pop("JAX_NUM_PROCESSES", None)
    env.pop("JAX_PROCESS_ID", None)
    import tempfile

    log = tempfile.TemporaryFile(mode="w+")  # a file, not a pipe: workers never block on output
    proc = subprocess.Popen([sys.executable, "-m", "benchmarks.two_process_check", "--worker", *args],
                            cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT, text=True, **popen)
    proc.log = log
    return proc


def finish(proc: subprocess.Popen, what: str, timeout: float = 900) -> dict:
    proc.wait(timeout=timeout)
    proc.log.seek(0)
    out = proc.log.read()
    if proc.returncode != 0:
        raise RuntimeError(f"{what} failed (rc {proc.returncode}):\n{out[-4000:]}")
    last = [l for l in out.splitlines() if l.startswith("{")]
    return json.loads(last[-1])


def finish_all(procs: dict, timeout: float = 900) -> dict:
    """Wait for every process; if one fails (or time runs out) stop the others
    (a crashed peer otherwise leaves the rest waiting at a barrier) and raise."""
    deadline = time.monotonic() + timeout
    pending = dict(procs)
    while pending:
        for name, pr in list(pending.items()):
            if pr.poll() is not None:
                del pending[name]
                if pr.returncode != 0:
                    for other in pending.values():
                        other.kill()
                    finish(pr, name)  # raises with its output
        if pending and time.monotonic() > deadline:
            for pr in pending.values():
                pr.kill()
            raise RuntimeError(f"timed out after {timeout}s waiting for {sorted(pending)}")
        time.sleep(0.5)
    return {name: finish(pr, name) for name, pr in procs.items()}


def compare(a, b, path="", rtol=1e-9, atol=1e-12) -> list[str]:
    """Differences between two results documents' ``results`` / ``evaluation`` trees."""
    if isinstance(a, dict):
        if set(a) != set(b):
            return [f"{path}: keys {sorted(a)} vs {sorted(b)}"]
        return [d for k in a for d in compare(a[k], b[k], f"{path}.{k}", rtol, atol)]
    if isinstance(a, list) and any(isinstance(v, dict) for v in a):  # e.g. a design grid's cells
        if not isinstance(b, list) or len(a) != len(b):
            return [f"{path}: {len(a)} entries vs {b!r:.80}"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in compare(x, y, f"{path}[{i}]", rtol, atol)]
    if isinstance(a, str) or isinstance(b, str) or (
            isinstance(a, list) and any(isinstance(v, str) for v in a)):  # names, e.g. "chain"
        return [] if a == b else [f"{path}: {a!r} vs {b!r}"]
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if x.shape != y.shape:
        return [f"{path}: shape {x.shape} vs {y.shape}"]
    if not np.allclose(x, y, rtol=rtol, atol=atol, equal_nan=True):
        return [f"{path}: max |diff| {np.nanmax(np.abs(x - y))}"]
    return []


def load_results(out: str) -> dict:
    with open(os.path.join(out, "results.json")) as f:
        r = json.load(f)
    return {k: r[k] for k in ("results", "evaluation", "cells") if k in r}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--worker":
        return worker(argv[1:])
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--devices-per-process", type=int, default=2)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--work", default="/tmp/softpeg_two_process_check")
    a = p.parse_args(argv)
    import shutil

    shutil.rmtree(a.work, ignore_errors=True)
    os.makedirs(a.work)
    one, two = os.path.join(a.work, "one_process"), os.path.join(a.work, "two_processes")
    coord = f"127.0.0.1:{free_port()}"
    t0 = time.perf_counter()
    procs = {"one process": spawn([one, "single", "--seeds", str(a.seeds)], 1)}
    for i in range(2):
        procs[f"process {i}"] = spawn([two, "mesh", "--seeds", str(a.seeds), "--coordinator", coord,
                                       "--num-processes", "2", "--process-id", str(i)],
                                      a.devices_per_process)
    infos = list(finish_all(procs).values())
    wall = time.perf_counter() - t0
    for name, info in zip(("one process", "process 0", "process 1"), infos):
        print(f"{name}: {info}")
    diffs = compare(load_results(one), load_results(two))
    ckpts = sorted(os.listdir(os.path.join(two, "checkpoints")))
    print(f"two-process run folder: {sorted(os.listdir(two))}; checkpoints {ckpts}")
    print(f"total wall {wall:.1f}s (all three processes concurrently)")
    if diffs:
        print("MISMATCH:\n  " + "\n  ".join(diffs))
        return 1
    print(f"OK: the two-process results.json ({a.seeds} sessions over "
          f"{2 * a.devices_per_process} devices in 2 processes) equals the one-process run")
    return 0


if __name__ == "__main__":
    sys.exit(main())
