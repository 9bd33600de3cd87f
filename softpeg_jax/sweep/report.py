"""Fig. 4 plot, markdown table and the statistical comparison of a sweep's results.

Works on the ``results.json`` document (plain lists), so it can re-plot any
finished run: ``plot_fig4(json.load(open("DIR/results.json")), "fig.png")``
(``softpeg sweep --out DIR --report`` rewrites the outputs of an interrupted one).
"""

from __future__ import annotations

import io
import math

import numpy as np

from softpeg_jax.names import LEARNED
from softpeg_jax.fileio import atomic_write_bytes

TABLE_TRIALS = (1, 5, 10, 20)
UNITS = {"fit": "m", "align": "rad", "insertion": "m"}
STATE_NAME = {"fit": "y", "align": "α", "insertion": "z"}
VARIANT_LABEL = {
    "low": "w/ lower dim. system (proposed)",
    "full": "w/o lower dim. system",
    "low_pos": "lower dim., positions only",
    "full_pos": "full dim., positions only",
}


def trials_to_converge(success: np.ndarray) -> np.ndarray:
    """Per session, the first learning trial (1-based) from which every trial succeeds.

    Args:
      success: (sessions, trials) bool.
    Returns:
      (sessions,) float: the trial number, or ``nan`` if the last trial failed.
    """
    success = np.asarray(success, bool)
    # suffix_all[:, t] is True iff success[:, t:] are all True
    suffix_all = np.flip(np.logical_and.accumulate(np.flip(success, 1), axis=1), 1)
    out = np.full(success.shape[0], np.nan)
    for s in range(success.shape[0]):
        idx = np.flatnonzero(suffix_all[s])
        if idx.size:
            out[s] = idx[0] + 1
    return out


def mann_whitney(a: np.ndarray, b: np.ndarray) -> float:
    """Two-sided Mann–Whitney U p-value (scipy's ``method='auto'``: exact for small samples
    without ties, else the normal approximation with tie and continuity corrections).

    Non-finite values are left out; nan if a side is then empty; 1.0 if every value of
    both sides is the same.
    """
    from scipy import stats

    a = np.asarray(a, float)
    b = np.asarray(b, float)
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    if a.size == 0 or b.size == 0:
        return float("nan")
    if np.all(a == a[0]) and np.all(b == a[0]):
        return 1.0
    return float(stats.mannwhitneyu(a, b, alternative="two-sided").pvalue)


def session_mean(x: np.ndarray, axis: int = 0) -> np.ndarray:
    """Mean over the finite values along ``axis`` (nan, inf left out); nan where none is."""
    x = np.asarray(x, float)
    finite = np.isfinite(x)
    n = np.sum(finite, axis=axis)
    total = np.sum(np.where(finite, x, 0.0), axis=axis)
    return np.where(n > 0, total / np.maximum(n, 1), np.nan)


def session_std(x: np.ndarray, axis: int = 0) -> np.ndarray:
    """Sample standard deviation (ddof = 1) over the finite values along ``axis``;
    0 where exactly one is finite (the spread of one session is shown as 0), nan
    where none is."""
    x = np.asarray(x, float)
    finite = np.isfinite(x)
    n = np.sum(finite, axis=axis, keepdims=True)
    dev = np.where(finite, x - np.expand_dims(session_mean(x, axis), axis), 0.0)
    var = np.sum(dev * dev, axis=axis, keepdims=True) / np.maximum(n - 1, 1)
    return np.squeeze(np.where(n >= 2, np.sqrt(var), np.where(n == 1, 0.0, np.nan)), axis=axis)


def table_trials(n_learning_trials: int) -> list[int]:
    """The learning trials the table shows: those of TABLE_TRIALS that ran, and the last."""
    return sorted({t for t in TABLE_TRIALS if t <= n_learning_trials} | {n_learning_trials})


#: the variant pairs compared (the paper's method first)
PAIRS = (("low", "full"), ("low_pos", "full_pos"))
#: the paper's real-robot success rates after 1 random + 5 learning trials (Sec. V-B-2)
PAPER_ROBOT_RATES = {"fit": (8, 10), "align": (9, 10), "insertion": (10, 10)}


def compared_pair(variants) -> tuple[str, str] | None:
    """The (lower-dimensional, full) pair of ``variants`` the report compares, if any."""
    for a, b in PAIRS:
        if a in variants and b in variants:
            return a, b
    return None


def effect_sizes(low_err: np.ndarray, full_err: np.ndarray, low_succ: np.ndarray, full_succ: np.ndarray,
                 n_boot: int = 10000, seed: int = 0) -> dict:
    """Bootstrap 95 % intervals (sessions resampled) of low − full: the mean of the
    final-trial errors, the mean of the per-session mean errors, and the converged
    fraction (a session has converged iff its last trial succeeded)."""
    from softpeg_jax.stats import bootstrap_difference

    def diff(a, b):
        a, b = np.asarray(a, float), np.asarray(b, float)
        if not (np.isfinite(a).any() and np.isfinite(b).any()):
            return None
        return bootstrap_difference(a, b, n_boot=n_boot, seed=seed)

    return {"final_error": diff(low_err[:, -1], full_err[:, -1]),
            "mean_error": diff(_session_means(low_err), _session_means(full_err)),
            "converged_fraction": diff(low_succ[:, -1], full_succ[:, -1])}


def seed_conclusions(results: dict) -> dict | None:
    """With several master seeds: per primitive, the low-vs-full comparisons within
    each seed's sessions and which conclusions hold in all of them
    (:func:`softpeg_jax.stats.conclusions_across_seeds`); None for one seed."""
    from softpeg_jax.stats import conclusions_across_seeds

    cfg = results.get("config", {})
    seeds, n = cfg.get("seeds", [cfg.get("seed")]), cfg.get("n_seeds")
    if len(seeds) < 2 or not isinstance(n, int):
        return None
    pair = compared_pair(cfg.get("variants", ()))
    if pair is None:
        return None
    per_seed = []
    for i in range(len(seeds)):
        rows = slice(i * n, (i + 1) * n)
        q = {}
        for primitive, per_var in results["results"].items():
            lo, fu = (np.asarray(per_var[v]["error"], float)[rows] for v in pair)
            q[f"{primitive} final error"] = (lo[:, -1], fu[:, -1])
            q[f"{primitive} per-session mean error"] = (_session_means(lo), _session_means(fu))
        per_seed.append(q)
    out = conclusions_across_seeds(per_seed, labels=pair)
    out["master_seeds"] = list(seeds)
    return out


def summarise(results: dict) -> dict:
    """Per primitive and variant: errors (mean and sample std over sessions) at the
    table's trials, convergence, success; per primitive the low-vs-full tests.

    A session with a non-finite error (a caught numerical failure) is left out of the
    error statistics and the tests (``n_sessions_tested`` says how many remain) and
    counts as a failure in the success rates.
    """
    out = {}
    for primitive, per_var in results["results"].items():
        out[primitive] = {}
        for v, r in per_var.items():
            err = np.asarray(r["error"], float)
            succ = np.asarray(r["success"], bool)
            conv = trials_to_converge(succ)
            row = {
                "n_sessions": int(err.shape[0]),
                "n_trials": int(err.shape[1]),
                "error_at": {
                    t: (float(session_mean(err[:, t - 1])), float(session_std(err[:, t - 1])))
                    for t in table_trials(err.shape[1])
                },
                # equal to final_success_rate: a session has converged iff its last trial succeeded
                "converged_fraction": float(np.mean(np.isfinite(conv))),
                "trials_to_converge_median": float(np.nanmedian(conv)) if np.any(np.isfinite(conv)) else math.nan,
                "final_success_rate": float(np.mean(succ[:, -1])),
                "nan_sessions": int(np.any(np.asarray(r.get("nan", [[False]]), bool), axis=1).sum()),
            }
            ev = results.get("evaluation", {}).get(primitive, {}).get(v)
            if ev:
                row["eval_success_rate"] = ev["success_rate"]
                if len(ev.get("chain", ())) > 1:
                    row["eval_chain_success_rate"] = ev["chain_success_rate"]
                    row["eval_graph_success_rate"] = ev["graph_success_rate"]
            out[primitive][v] = row
        pair = compared_pair(per_var)
        if pair is not None:
            low, full = pair
            lo = np.asarray(per_var[low]["error"], float)
            fu = np.asarray(per_var[full]["error"], float)
            lo_m, fu_m = _session_means(lo), _session_means(fu)
            out[primitive]["_test"] = {
                "pair": [low, full],
                "effect": effect_sizes(lo, fu, np.asarray(per_var[low]["success"], bool),
                                       np.asarray(per_var[full]["success"], bool)),
                "final_error_p": mann_whitney(lo[:, -1], fu[:, -1]),
                "mean_error_p": mann_whitney(lo_m, fu_m),
                # the means of what mean_error_p compares: the per-session mean errors
                "low_mean_error": float(np.nanmean(lo_m)) if np.any(np.isfinite(lo_m)) else math.nan,
                "full_mean_error": float(np.nanmean(fu_m)) if np.any(np.isfinite(fu_m)) else math.nan,
                "n_sessions_tested": {"low": [int(np.isfinite(lo[:, -1]).sum()), int(np.isfinite(lo_m).sum())],
                                      "full": [int(np.isfinite(fu[:, -1]).sum()), int(np.isfinite(fu_m).sum())]},
                "n_sessions": {"low": int(lo.shape[0]), "full": int(fu.shape[0])},
            }
    return out


def _session_means(err: np.ndarray) -> np.ndarray:
    """(sessions,) mean error over the trials; nan for a session with a non-finite one."""
    return np.where(np.all(np.isfinite(err), axis=1), np.mean(np.where(np.isfinite(err), err, 0.0), axis=1),
                    np.nan)


# results.json stays in SI units (m, rad); the table and the plot show mm and degrees
DISPLAY = {"m": (1e3, "mm"), "rad": (180.0 / math.pi, "deg")}


def error_display(primitive: str) -> tuple[float, str]:
    """(scale from results.json's SI units, unit shown) of a primitive's error."""
    unit = UNITS.get(primitive, "")
    return DISPLAY.get(unit, (1.0, unit))


def _fmt(mean_std: tuple[float, float], primitive: str) -> str:
    scale, u = error_display(primitive)
    m, s = mean_std
    if not np.isfinite(m):  # no session with a finite error at this trial
        return "—"
    return f"{m * scale:.2f} ± {s * scale:.2f} {u}"


def _heading(results: dict) -> list[str]:
    """The table's title line (sessions, seeds, trials, rate, protocol, device) and, for
    an interrupted run's report, the primitives it finished."""
    cfg = results.get("config", {})
    train = cfg.get("train", cfg)  # nested since the training block; flat in older run folders
    seeds = cfg.get("seeds", [cfg.get("seed", "?")])
    n_sessions = cfg["n_seeds"] * len(seeds) if isinstance(cfg.get("n_seeds"), int) else "?"
    seed_text = f"master seed {seeds[0]}" if len(seeds) == 1 else (
        f"master seeds {', '.join(map(str, seeds))} ({cfg.get('n_seeds')} sessions each)")
    lines = [f"# Fig. 4 table — {n_sessions} sessions per variant ({seed_text}), "
             f"{train.get('n_random_trials', '?')} random + {train.get('n_learning_trials', '?')} learning "
             f"trials, {train.get('control_hz', 20.0):g} Hz, protocol {cfg.get('protocol', '?')}, "
             f"device {results.get('device', '?')}", ""]
    if results.get("partial"):
        part = results["partial"]
        lines += [f"Interrupted run: finished {', '.join(part['finished'])} of the planned "
                  f"{', '.join(part['planned'])}.", ""]
    return lines


def _rows(summ: dict):
    """(primitive, variant, row) of every primitive and variant of a :func:`summarise`
    summary (not its ``_``-keyed entries, such as the test)."""
    return [(p, v, row) for p, per in summ.items() for v, row in per.items() if not v.startswith("_")]


def _row_cells(primitive: str, row: dict, trials: list[int]) -> list[str]:
    """One variant's cells after its primitive and variant: errors at ``trials``,
    convergence, success and the evaluation's rates ("—" where it has none)."""
    cells = [_fmt(row["error_at"][t], primitive) if t in row["error_at"] else "—" for t in trials]
    conv = row["trials_to_converge_median"]
    rate = lambda key: f"{row[key]:.0%}" if key in row else "—"  # noqa: E731
    return cells + ["—" if not np.isfinite(conv) else f"{conv:g}", f"{row['final_success_rate']:.0%}",
                    rate("eval_success_rate"), rate("eval_chain_success_rate"), rate("eval_graph_success_rate")]


def _error_table(summ: dict) -> list[str]:
    """The table proper: a row per primitive and variant, and the note on its columns."""
    # every row's table trials (the variants of a sweep share n_learning_trials; a hand-made
    # document may not): each row's last trial has its column
    trials = sorted({t for _, _, row in _rows(summ) for t in row["error_at"]})
    head = ["primitive", "variant"] + [f"error @ trial {t}" for t in trials] + [
        "trials to converge (median of the converged)", "success @ last trial (= converged)", "eval success",
        "eval chain success", "eval skill graph"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join([p, v] + _row_cells(p, row, trials)) + " |" for p, v, row in _rows(summ)]
    return lines + ["", "Errors: mean ± sample standard deviation (ddof = 1) over the sessions, at the end "
                    "of the learning trial; *trials to converge*: the first trial from which every later "
                    "one succeeds (a session has converged iff its last trial succeeded)."]


def _significance_lines(primitive: str, t: dict) -> list[str]:
    """One primitive's Mann–Whitney p-values, mean errors and effect sizes (its ``_test``)."""
    scale, u = error_display(primitive)
    low, full = t["pair"]
    n, tested = t["n_sessions"], t["n_sessions_tested"]
    left_out = "" if tested["low"] == [n["low"]] * 2 and tested["full"] == [n["full"]] * 2 else (
        f"; sessions tested low {tested['low'][0]}/{tested['low'][1]} of {n['low']}, full "
        f"{tested['full'][0]}/{tested['full'][1]} of {n['full']} (final/mean; non-finite errors left out)")
    lines = [f"- {primitive}: final-trial error p = {t['final_error_p']:.3g}; "
             f"per-session mean error p = {t['mean_error_p']:.3g} "
             f"(mean of the per-session mean errors: {low} {t['low_mean_error'] * scale:.4g} vs {full} "
             f"{t['full_mean_error'] * scale:.4g} {u}{left_out})"]
    eff = t.get("effect", {})
    parts = []
    for key, label, sc, unit in (("final_error", "final-trial error", scale, f" {u}"),
                                 ("mean_error", "per-session mean error", scale, f" {u}"),
                                 ("converged_fraction", "converged fraction", 100.0, " points")):
        e = eff.get(key)
        if e is not None:
            parts.append(f"{label} {e['estimate'] * sc:+.3g}{unit} [{e['ci'][0] * sc:+.3g}, "
                         f"{e['ci'][1] * sc:+.3g}]")
    return lines + (["  - effect: " + "; ".join(parts)] if parts else [])


def _significance(summ: dict) -> list[str]:
    """The significance section: its header and each tested primitive's lines (none
    without a pair of variants to compare)."""
    tests = [(p, per["_test"]) for p, per in summ.items() if "_test" in per]
    if not tests:
        return []
    low, full = tests[0][1]["pair"]
    lines = ["", f"Significance (two-sided Mann–Whitney U, {low} vs {full}) and effect sizes "
             f"({low} − {full}, bootstrap 95 % intervals over the sessions):", ""]
    return lines + [line for p, t in tests for line in _significance_lines(p, t)]


def _across_seeds(results: dict) -> list[str]:
    """The comparisons that hold in every master seed and in some (none with one seed)."""
    across = seed_conclusions(results)
    if across is None:
        return []
    seeds = ", ".join(map(str, across["master_seeds"]))
    lines = ["", f"Across master seeds {seeds} (each seed's sessions tested on their own; "
             "Mann–Whitney one-sided at 0.05, bootstrap 95 % intervals):", ""]
    lines += [f"- holds in every seed: {c}" for c in across["holds_in_all"]
              if "CI contains 0" not in c] or ["- no comparison holds in every seed"]
    return lines + [f"- holds in some seeds only: {c}" for c in across["holds_in_some"]
                    if "CI contains 0" not in c]


def _evaluation_note(results: dict) -> list[str]:
    """What the *eval* columns mean: of a chain of primitives, or of one from its own start."""
    chains = {tuple(ev.get("chain", ())) for per in results.get("evaluation", {}).values()
              for ev in per.values()}
    if any(len(c) > 1 for c in chains):
        return ["", "Evaluation: each primitive starts where the learned earlier ones end (the "
                "skill graph's order, every primitive for its horizon). *eval success*: this "
                "primitive's success condition at its end; *eval chain success*: every "
                "primitive of the chain met its success condition in the same run; *eval skill "
                "graph*: every hand-over of the chain held as in the skill graph (transition "
                "condition of a primitive and pre-condition of the next) and this primitive "
                "succeeded — one attempt, no retries. A primitive that met its error condition "
                "(left its operating range) at any step has not succeeded."]
    if chains:
        return ["", "*eval success*: the primitive's success condition at the end of a run from "
                "its own start distribution, its error condition (outside its operating range) "
                "never met on the way."]
    return []


def markdown_table(results: dict) -> str:
    """The sweep's table (markdown): errors, convergence, success, significance (a design grid's: per cell)."""
    if results.get("cells"):
        from softpeg_jax.sweep.design_report import design_markdown
        return design_markdown(results)
    summ = summarise(results)
    lines = _heading(results) + _error_table(summ) + _significance(summ) + _across_seeds(results)
    lines += _evaluation_note(results)
    nan_total = sum(row["nan_sessions"] for _, _, row in _rows(summ))
    lines += ["", f"Sessions with a caught numerical failure: {nan_total}.", ""]
    if is_robot_protocol(results):
        lines += ["## Success after learning, beside the paper's real robot (Sec. V-B-2)", "",
                  "Sessions whose last learning trial met the primitive's success condition:", "",
                  rates_beside_paper(results), ""]
    if results.get("graph"):
        lines += [graph_section(results)]
    return "\n".join(lines)


def is_robot_protocol(results: dict) -> bool:
    """Whether a document is of the paper's real-robot protocol (sequential, 5 Hz)."""
    cfg = results.get("config", {})
    return cfg.get("protocol") == "sequential" and cfg.get("train", {}).get("control_hz") == 5.0


def rates_beside_paper(results: dict) -> str:
    """Markdown: per primitive and variant, the sessions whose last learning trial met the
    primitive's success condition (k/n; Sec. V-B-2's "success rate after learning")
    beside the paper's k/10."""
    per0 = next(iter(results["results"].values()))
    variants = [v for v in results.get("config", {}).get("variants", per0) if v in per0]
    lines = ["| primitive | paper, real robot | " + " | ".join(variants) + " |",
             "|---|---|" + "---|" * len(variants)]
    for primitive, per in results["results"].items():
        k, n = PAPER_ROBOT_RATES[primitive]
        cells = [primitive, f"{k}/{n}"]
        for v in variants:
            last = np.asarray(per[v]["success"], bool)[:, -1]
            cells.append(f"{int(last.sum())}/{last.size}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _rate(k: int, n: int) -> str:
    return f"{k}/{n} ({k / n:.0%})" if n else "—"


def graph_section(results: dict) -> str:
    """The learned skill graph's table (markdown) of a results or graph document."""
    graph = results["graph"]
    any_v = next(iter(graph.values()))
    lines = [f"## Learned skill graph: approach and contact designed; fit, align and insertion "
             f"learned ({any_v['runs']} runs per variant, at most {any_v['retries']} retries, "
             f"{any_v['control_hz']:g} Hz)", "",
             "| variant | inserted (end to end) | 95 % CI | fit | align | insertion | mean attempts | "
             "time to insertion |", "|---|---|---|---|---|---|---|---|"]
    for v, g in graph.items():
        counts = g["primitive_counts"]
        cells = [v, _rate(g["inserted"], g["runs"]), f"{g['ci95'][0]:.0%}–{g['ci95'][1]:.0%}"]
        cells += [_rate(*counts[p]) for p in LEARNED]
        t = g.get("time_to_insertion_s")
        cells += [f"{g['mean_attempts']:.2f}", "—" if t is None else f"{t:.1f} s"]
        lines.append("| " + " | ".join(cells) + " |")
    if is_robot_protocol(results):
        paper = " · ".join(f"{p} {k}/{n}" for p, (k, n) in PAPER_ROBOT_RATES.items())
        prod = np.prod([k / n for k, n in PAPER_ROBOT_RATES.values()])
        lines += ["", f"Paper, real robot after 1 random + 5 learning trials (Sec. V-B-2): {paper}; "
                  f"the three in a row ≈ {prod:.0%}. Here, per 10 graph runs: " + "; ".join(
                      f"{v} {10 * g['success_rate']:.1f}/10" for v, g in graph.items()) + "."]
    lines += ["", "Each run: a new reset, approach → contact → fit → align → insertion with every "
              "node's pre-condition, error condition and transition; a failed attempt goes back to "
              "the pre-condition (approach). A primitive's column: its successful finishes over the "
              "times it was entered (from where the earlier nodes left the peg, retries included). "
              "Time to insertion: mean over the inserted runs.", ""]
    return "\n".join(lines)


def plot_fig4(results: dict, path: str) -> None:
    """Write :func:`fig4_png` to ``path`` atomically (the old file or the whole new one)."""
    atomic_write_bytes(path, fig4_png(results))


def fig4_png(results: dict) -> bytes:
    """The Fig. 4 plot as PNG bytes: one panel per primitive, error vs learning trial,
    mean ± sample std over sessions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    prims = list(results["results"])
    fig, axes = plt.subplots(1, len(prims), figsize=(4.2 * len(prims), 3.4), squeeze=False)
    colors = {"low": "tab:blue", "full": "tab:red", "low_pos": "tab:cyan", "full_pos": "tab:orange"}
    for ax, primitive in zip(axes[0], prims):
        for v, r in results["results"][primitive].items():
            scale = error_display(primitive)[0]
            err = np.asarray(r["error"], float) * scale
            t = np.arange(1, err.shape[1] + 1)
            mean, std = session_mean(err, 0), session_std(err, 0)
            ax.errorbar(t, mean, yerr=std, color=colors.get(v), marker="o", ms=3, capsize=2,
                        label=VARIANT_LABEL.get(v, v))
        unit = error_display(primitive)[1]
        ax.set_title(primitive)
        ax.set_xlabel("learning trial")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_ylabel(f"{STATE_NAME.get(primitive, '')} error [{unit}]")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    return buf.getvalue()


def clip_gif(config, clip: dict, variant: str) -> bytes:
    """The GIF of one learned graph run (bytes), headless; ``config``: the sweep's
    :class:`~softpeg_jax.sweep_config.SweepConfig`."""
    import os
    import tempfile

    from softpeg_jax.render import write_clip

    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "clip.gif")
        write_clip(path, clip["qpos_trace"], clip["node_trace"], clip["obs_trace"],
                   config=config.train.env, dt=config.train.env.dt,
                   title=f"{variant}, session {int(clip['session'])}")
        with open(path, "rb") as fh:
            return fh.read()


def graph_png(graph: dict) -> bytes:
    """The bar chart of graph success per primitive and variant (PNG bytes)."""
    import os
    import tempfile

    from softpeg_jax.render import plot_graph_success

    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "graph.png")
        plot_graph_success(path, graph)
        with open(path, "rb") as fh:
            return fh.read()
