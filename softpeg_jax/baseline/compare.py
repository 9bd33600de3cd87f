"""The model-free baselines against PILCO, in environment steps and in robot time.

Works on plain documents: a ``softpeg baseline`` folder's ``results.json``
(:mod:`softpeg_jax.baseline.cli`) and a ``softpeg sweep`` run's
``results.json``. A PILCO session's trial k (random trials first) has taken
k·T environment steps; its success rate at a trial is the fraction of the
sweep's sessions whose trial succeeded, its error the median over sessions.
"""

from __future__ import annotations

import math

import numpy as np


def pilco_marks(sweep_results: dict, primitive: str, variant: str) -> dict:
    """PILCO's learning trials as points on the baseline's axes.

    Returns ``{"trial": [1..n], "steps": [...], "success": [...], "error": [...],
    "wall_s": [...], "horizon": T, "control_hz": hz, "n_sessions": S}``; ``wall_s``
    is the sweep's wall time to the end of the trial (every session and variant
    of the sweep trained together in it). ValueError naming what is missing.
    """
    from softpeg_jax.sweep_config import SweepConfig

    try:
        config = SweepConfig.from_json(sweep_results["config"])
        res = sweep_results["results"][primitive][variant]
    except KeyError as e:
        raise ValueError(f"the sweep results have no {primitive}/{variant} ({e} missing)") from None
    T = config.train_config(primitive, variant).T
    success = np.asarray(res["success"], bool)
    error = np.asarray(res["error"], float)
    n_random = config.train.n_random_trials
    trial = np.arange(1, success.shape[1] + 1)
    timing = sweep_results.get("timing", {})
    init_s = timing.get(f"{primitive}/init_s", math.nan)
    per_trial = timing.get(f"{primitive}/learn_s", math.nan) / max(success.shape[1], 1)
    return {"trial": trial.tolist(), "steps": ((n_random + trial) * T).tolist(),
            "success": success.mean(0).tolist(), "error": np.nanmedian(error, 0).tolist(),
            "wall_s": (init_s + trial * per_trial).tolist(), "horizon": T,
            "control_hz": config.train.env.control_hz, "n_sessions": int(success.shape[0])}


def mean_curve(doc: dict) -> dict:
    """A baseline folder's evaluations averaged over its seeds, at the steps every seed
    evaluated at: ``{"steps", "success", "error", "wall_s", "n_seeds"}``."""
    runs = doc["runs"]
    n = min(len(r["steps"]) for r in runs)
    steps = [r["steps"][:n] for r in runs]
    if any(s != steps[0] for s in steps):
        raise ValueError("the seeds evaluated at different steps; they cannot be averaged")
    out = {"steps": steps[0], "n_seeds": len(runs)}
    for k in ("success", "error", "wall_s"):
        out[k] = np.mean([r[k][:n] for r in runs], axis=0).tolist()
    return out


def steps_to_success(doc: dict, target: float) -> dict:
    """The environment steps at which a baseline first reaches the success rate ``target``:
    ``{"mean_curve": steps or None, "per_seed": [steps or None, ...]}`` (None: not within
    the run)."""

    def first(steps, success):
        hit = [s for s, v in zip(steps, success) if v >= target - 1e-12]
        return hit[0] if hit else None

    curve = mean_curve(doc)
    return {"mean_curve": first(curve["steps"], curve["success"]),
            "per_seed": [first(r["steps"], r["success"]) for r in doc["runs"]]}


def comparison_rows(baselines: dict[str, dict], marks: dict, after_trial: int = 5) -> list[dict]:
    """One row per method: the steps (and robot seconds at 20 Hz and 5 Hz) to reach the
    success rate PILCO reaches after ``after_trial`` learning trials.

    ``baselines``: label -> a baseline folder's results.json; ``marks``: :func:`pilco_marks`.
    """
    k = min(after_trial, len(marks["trial"]))
    target = marks["success"][k - 1]
    rows = [{"method": f"PILCO, {k} learning trials (random trials included)", "target": target, "steps": marks["steps"][k - 1],
             "per_seed": None, "max_steps": marks["steps"][-1]}]
    for label, doc in baselines.items():
        hit = steps_to_success(doc, target)
        rows.append({"method": label, "target": target, "steps": hit["mean_curve"],
                     "per_seed": hit["per_seed"], "max_steps": mean_curve(doc)["steps"][-1]})
    for row in rows:
        for hz in (20, 5):
            row[f"robot_s_{hz}hz"] = None if row["steps"] is None else row["steps"] / hz
    return rows


def comparison_table(rows: list[dict]) -> str:
    """Markdown table of :func:`comparison_rows`."""
    lines = [f"steps to PILCO's success rate ({rows[0]['target']:.0%}):", "",
             "| method | env steps | robot time at 20 Hz | at 5 Hz | per seed |", "|---|---|---|---|---|"]

    def secs(s):
        if s is None:
            return "—"
        return f"{s:.0f} s" if s < 120 else (f"{s / 60:.0f} min" if s < 7200 else f"{s / 3600:.1f} h")

    for r in rows:
        steps = f"not within {r['max_steps']:,}" if r["steps"] is None else f"{r['steps']:,}"
        per = "—" if r["per_seed"] is None else ", ".join("—" if s is None else f"{s:,}" for s in r["per_seed"])
        lines.append(f"| {r['method']} | {steps} | {secs(r['robot_s_20hz'])} | {secs(r['robot_s_5hz'])} | {per} |")
    return "\n".join(lines) + "\n"
