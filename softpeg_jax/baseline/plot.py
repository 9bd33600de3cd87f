"""Learning curves of model-free baselines, with PILCO's trials marked on the same axes."""

from __future__ import annotations

import io

import numpy as np

from softpeg_jax.baseline.compare import mean_curve

_COLORS = ("tab:green", "tab:purple", "tab:brown", "tab:olive", "tab:gray", "tab:pink")


def curves_png(baselines: dict[str, dict], pilco: dict[str, dict] | None = None) -> bytes:
    """PNG bytes: success at the episode end and the important-state error against
    environment steps (log axis) and against wall-clock seconds.

    Args:
      baselines: label -> a ``softpeg baseline`` folder's results.json (thin lines: seeds,
        thick: their mean).
      pilco: label -> :func:`~softpeg_jax.baseline.compare.pilco_marks` (points per trial).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from softpeg_jax.sweep.report import STATE_NAME, error_display

    def positive(x, *ys):
        """The points with x > 0 (the log axes have no place for the evaluation at step 0)."""
        keep = np.asarray(x, float) > 0
        return (np.asarray(x, float)[keep],) + tuple(np.asarray(y, float)[keep] for y in ys)

    docs = list(baselines.values())
    primitive = docs[0]["config"]["primitive"]
    scale, unit = error_display(primitive)
    fig, axes = plt.subplots(2, 2, figsize=(10, 6.6), squeeze=False)
    for i, (label, doc) in enumerate(baselines.items()):
        c = _COLORS[i % len(_COLORS)]
        for r in doc["runs"]:
            for col, x in ((0, "steps"), (1, "wall_s")):
                xs, succ, err = positive(r[x], r["success"], r["error"])
                axes[0, col].plot(xs, succ, color=c, lw=0.6, alpha=0.4)
                axes[1, col].plot(xs, err * scale, color=c, lw=0.6, alpha=0.4)
        m = mean_curve(doc)
        for col, x in ((0, "steps"), (1, "wall_s")):
            xs, succ, err = positive(m[x], m["success"], m["error"])
            axes[0, col].plot(xs, succ, color=c, lw=2, label=f"{label} ({m['n_seeds']} seeds)")
            axes[1, col].plot(xs, err * scale, color=c, lw=2)
    for j, (label, marks) in enumerate((pilco or {}).items()):
        c = ("tab:blue", "tab:red", "tab:cyan", "tab:orange")[j % 4]
        for col, x in ((0, "steps"), (1, "wall_s")):
            axes[0, col].plot(marks[x], marks["success"], "o-", color=c, ms=4,
                              label=f"{label} ({marks['n_sessions']} sessions)")
            axes[1, col].plot(marks[x], np.asarray(marks["error"]) * scale, "o-", color=c, ms=4)
    for col, xlabel in ((0, "environment steps (one PILCO trial = T steps)"), (1, "wall-clock [s]")):
        for row in (0, 1):
            axes[row, col].set_xscale("log")
            axes[row, col].set_xlabel(xlabel)
        axes[0, col].set_ylabel("success at the episode end")
        axes[0, col].set_ylim(-0.03, 1.03)
        axes[1, col].set_ylabel(f"{STATE_NAME.get(primitive, '')} error at the end [{unit}]")
        axes[1, col].set_yscale("log")
    axes[0, 0].legend(fontsize=7, loc="best")
    cfg = docs[0]["config"]
    fig.suptitle(f"{primitive}: model-free baselines vs PILCO ({cfg['control_hz']:g} Hz)")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()
