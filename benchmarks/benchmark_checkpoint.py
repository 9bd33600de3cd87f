"""What a sweep's per-trial checkpoint costs the host.

Saves a sweep state of the preset's sizes (every variant's batched sessions
with zeros for data, as ``new_session`` shapes them, the metrics of every
trial, the earlier primitives' policies) through ``RunFolder.save``, as the
sweep loop does after each learning trial (orbax, then the SHA-256 digests),
``--reps`` times per primitive into a temporary run folder, and prints one
row per primitive: the state's size and the save's wall time. A save runs
while the next trial does, so this is the time hidden behind the device's
work. The saves' host time of a real run is
``results.json``'s ``timing["{primitive}/checkpoint_s"]``.

    python -m benchmarks.benchmark_checkpoint [--preset paper] [--primitives fit,align,insertion] [--reps 5]
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import tempfile
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=("quick", "paper"), default="paper")
    ap.add_argument("--primitives", default="fit,align,insertion")
    ap.add_argument("--reps", type=int, default=5, help="saves timed per primitive (default 5)")
    a = ap.parse_args(argv)
    if a.reps < 1:
        ap.error(f"--reps must be a positive integer, got {a.reps}")
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from softpeg_jax import checkpoint as ckpt
    from softpeg_jax import sweep as sw
    from softpeg_jax.trainer.train import TrialMetrics
    from softpeg_jax.sweep.programs import session_keys
    from softpeg_jax.sweep.state import sweep_state

    base = sw.PRESETS[a.preset]
    prims = tuple(p.strip() for p in a.primitives.split(",") if p.strip())
    bad = [p for p in prims if p not in base.primitives]
    if bad or not prims:
        ap.error(f"--primitives must be a comma list of {','.join(base.primitives)}, got {a.primitives!r}")
    config = dataclasses.replace(base, primitives=prims)
    n_trials = config.n_random_trials + config.n_learning_trials
    dev = jax.devices()[0]
    print(f"# benchmark_checkpoint: {dev.platform} ({dev.device_kind}), jax {jax.__version__}; "
          f"preset {a.preset}, {config.n_seeds} sessions per variant; saves timed per primitive: {a.reps}")
    print(f"| primitive | state | save, median | save, max | × {config.n_learning_trials} learning trials |")
    print("|---|---|---|---|---|")
    zeros = lambda s: np.zeros(s.shape, s.dtype)  # noqa: E731
    policies: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        run = ckpt.RunFolder(tmp)
        run.create(config.to_json())
        try:
            for pi, primitive in enumerate(prims):
                progs = sw.primitive_programs(config, primitive)
                keys = session_keys(config, pi)
                sessions = jax.tree_util.tree_map(zeros, progs.session_shapes(keys))
                metrics = {p: {v: {k: np.zeros((config.n_seeds, n_trials))
                                   for k in TrialMetrics._fields} for v in config.variants}
                           for p in prims[: pi + 1]}
                state = sweep_state(pi, n_trials, sessions, metrics, policies, {}, {})
                nbytes = sum(x.nbytes for x in jax.tree_util.tree_leaves((sessions, metrics, policies)))
                times = []
                for r in range(a.reps + 1):  # the first save sets orbax up: not counted
                    state["progress"]["trial"] = config.n_random_trials + r
                    t0 = time.perf_counter()
                    run.save(state)
                    times.append(time.perf_counter() - t0)
                med = statistics.median(times[1:])
                print(f"| {primitive} | {nbytes / 2**20:.2f} MiB | {med * 1e3:.0f} ms | "
                      f"{max(times[1:]) * 1e3:.0f} ms | {med * config.n_learning_trials:.1f} s |", flush=True)
                policies[primitive] = {v: s.policy for v, s in sessions.items()}
        finally:
            run.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
