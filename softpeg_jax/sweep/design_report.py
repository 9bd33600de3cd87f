"""The report of a design-grid sweep: a table per cell, the best cell, the heat maps.

Works on the ``results.json`` document of a sweep with a design grid (its
``"cells"``: see :func:`softpeg_jax.sweep.results.design_cells`). Each cell's
numbers are :func:`softpeg_jax.sweep.report.summarise` of the cell's part of
the document, the same summary a sweep of that cell alone reports.
"""

from __future__ import annotations

import io
import math

import numpy as np

from softpeg_jax.design_grid import DESIGN_PARAMS, cell_label
from softpeg_jax.sweep import report as R

#: the heat maps' quantities: (key, title, colour map; "_r": larger is better)
HEAT_MAPS = (("final_error", "final error", "viridis"),
             ("final_success_rate", "success @ last trial", "viridis_r"),
             ("trials_to_converge_median", "trials to converge (median)", "viridis"))


def cell_document(results: dict, cell: dict) -> dict:
    """A cell's part of the document in the form :func:`~softpeg_jax.sweep.report.summarise`
    and the table read: its results, evaluation and graph, and the config."""
    doc = {"config": results.get("config", {}), "results": cell["results"],
           "evaluation": cell.get("evaluation", {})}
    if cell.get("graph"):
        doc["graph"] = cell["graph"]
    return doc


def cell_summaries(results: dict) -> list[dict]:
    """Per cell, :func:`~softpeg_jax.sweep.report.summarise` of its document, each row
    with ``final_error`` (mean over the sessions at the last learning trial) added."""
    out = []
    for cell in results["cells"]:
        summ = R.summarise(cell_document(results, cell))
        for _, _, row in R._rows(summ):
            row["final_error"] = row["error_at"][row["n_trials"]][0]
        out.append(summ)
    return out


def _rank_key(row: dict) -> tuple:
    """Best first: the higher last-trial success rate, then the lower final error."""
    err = row["final_error"]
    return (-row["final_success_rate"], err if np.isfinite(err) else math.inf)


def best_cells(results: dict) -> dict:
    """Per primitive and variant, the best cell: ``{"cell": index, "params",
    "final_success_rate", "successes": [k, n], "ci95": Wilson [lo, hi] of k/n,
    "final_error", "vs_next"}`` (``vs_next``: the bootstrap 95 % interval of its
    final-trial error minus the next best cell's, None with one cell or no finite errors)."""
    from softpeg_jax.stats import bootstrap_difference, wilson_interval

    summaries = cell_summaries(results)
    out: dict = {}
    for primitive, per in summaries[0].items():
        out[primitive] = {}
        for v in (v for v in per if not v.startswith("_")):
            order = sorted(range(len(summaries)), key=lambda c: _rank_key(summaries[c][primitive][v]))
            best, row = order[0], summaries[order[0]][primitive][v]
            last = np.asarray(results["cells"][best]["results"][primitive][v]["success"], bool)[:, -1]
            k, n = int(last.sum()), int(last.size)
            entry = {"cell": best, "params": results["cells"][best]["params"], "final_success_rate": k / n,
                     "successes": [k, n], "ci95": list(wilson_interval(k, n)), "final_error": row["final_error"],
                     "vs_next": None}
            if len(order) > 1:
                err = [np.asarray(results["cells"][c]["results"][primitive][v]["error"], float)[:, -1]
                       for c in order[:2]]
                if all(np.isfinite(e).any() for e in err):
                    entry["vs_next"] = dict(bootstrap_difference(*err), cell=order[1])
            out[primitive][v] = entry
    return out


def _best_lines(results: dict) -> list[str]:
    """The best cell of each primitive and variant, with its intervals."""
    lines = ["Best cell (highest success at the last learning trial, then lowest final error; "
             "Wilson 95 % interval of the success rate; bootstrap 95 % interval of its final error "
             "minus the next best cell's):", ""]
    for primitive, per in best_cells(results).items():
        scale, unit = R.error_display(primitive)
        for v, b in per.items():
            k, n = b["successes"]
            text = (f"- {primitive} / {v}: cell {b['cell']} ({cell_label(b['params'])}): success {k}/{n} "
                    f"[{b['ci95'][0]:.0%}, {b['ci95'][1]:.0%}], final error {b['final_error'] * scale:.3g} {unit}")
            d = b["vs_next"]
            if d is not None:
                text += (f"; vs cell {d['cell']}: {d['estimate'] * scale:+.3g} {unit} "
                         f"[{d['ci'][0] * scale:+.3g}, {d['ci'][1] * scale:+.3g}]")
            lines.append(text)
    return lines


def design_markdown(results: dict) -> str:
    """table.md of a design-grid sweep: the heading, the best cells, then per cell its
    table (:func:`~softpeg_jax.sweep.report.markdown_table`'s columns), its
    significance lines and its learned skill graph."""
    cfg = results.get("config", {})
    design = cfg.get("design", [])
    grid = " × ".join(f"{name} ({', '.join(f'{x:g}' for x in values)} {DESIGN_PARAMS[name].unit})".replace(" )", ")")
                      for name, values in design)
    lines = R._heading(results) + [f"## Wrist design: {len(results['cells'])} cells of {grid}; the "
                                   "sessions above are per cell, with the same session seeds in every cell", ""]
    lines += _best_lines(results) + [""]
    note = []
    for c, (cell, summ) in enumerate(zip(results["cells"], cell_summaries(results))):
        table = R._error_table(summ)
        table, note = table[:-2], table[-1:]  # the note on the columns: once, at the end
        lines += [f"### Cell {c}: {cell_label(cell['params'])}", ""] + table + R._significance(summ) + [""]
        if cell.get("graph"):
            lines += [R.graph_section(cell_document(results, cell)).replace("## ", "#### ", 1), ""]
    return "\n".join(lines + note + R._evaluation_note(results) + [""])


def grid_axes(results: dict) -> tuple[list[str], list[tuple[float, ...]], tuple[int, ...]]:
    """The design's names, value lists and the grid's shape (cells in C order)."""
    design = results["config"]["design"]
    names = [n for n, _ in design]
    values = [tuple(v) for _, v in design]
    return names, values, tuple(len(v) for v in values)


def heat_map_values(results: dict, primitive: str, variant: str, key: str) -> np.ndarray:
    """One quantity of :func:`cell_summaries` over the grid: an array of the grid's shape
    (final errors in the table's display units)."""
    _, _, shape = grid_axes(results)
    scale = R.error_display(primitive)[0] if key == "final_error" else 1.0
    vals = [s[primitive][variant][key] * scale for s in cell_summaries(results)]
    return np.asarray(vals, float).reshape(shape)


def design_png(results: dict) -> bytes:
    """The heat maps (PNG bytes): per primitive and quantity of :data:`HEAT_MAPS`
    (and per value of the design's further parameters) a row, per variant a
    panel, over the first two parameters (rows: the first, columns: the second)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names, values, shape = grid_axes(results)
    per_variant = results["cells"][0]["results"][next(iter(results["cells"][0]["results"]))]
    variants = [v for v in results["config"].get("variants", per_variant) if v in per_variant]  # the config's order
    rests = list(np.ndindex(*shape[2:]))
    rows = [(p, q, r) for p in results["cells"][0]["results"] for q in HEAT_MAPS for r in rests]
    fig, axes = plt.subplots(len(rows), len(variants), figsize=(3.8 * len(variants), 3.0 * len(rows)),
                             squeeze=False)
    for (primitive, (key, title, cmap), rest), ax_row in zip(rows, axes):
        for v, ax in zip(variants, ax_row):
            grid = heat_map_values(results, primitive, v, key)
            grid = grid[(slice(None),) * min(2, len(shape)) + rest]
            _heat_panel(ax, grid if grid.ndim == 2 else grid[None, :], names, values, cmap,
                        (0.0, 1.0) if key == "final_success_rate" else None)
            unit = f" [{R.error_display(primitive)[1]}]" if key == "final_error" else ""
            extra = "".join(f", {n}={values[2 + i][j]:g}" for i, (n, j) in enumerate(zip(names[2:], rest)))
            ax.set_title(f"{primitive} / {v}: {title}{unit}{extra}", fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def axis_labels(name: str, values) -> tuple[str, list[str]]:
    """A heat map axis of design parameter ``name``: its label with the unit and its tick
    labels; lengths (unit m) in mm, which is how clearances and peg widths are quoted."""
    unit, scale = DESIGN_PARAMS[name].unit, 1.0
    if unit == "m":
        unit, scale = "mm", 1e3
    return (f"{name} [{unit}]" if unit else name), [f"{x * scale:.4g}" for x in values]


def _heat_panel(ax, grid: np.ndarray, names: list[str], values: list, cmap: str,
                limits: tuple[float, float] | None) -> None:
    """One heat map (rows: the first parameter, columns: the second; one row when the
    design has one), each cell annotated with its value ("—" where nan, e.g. no session
    converged); ``limits``: the colour scale (None: the finite values' range)."""
    finite = grid[np.isfinite(grid)]
    if limits is None and finite.size:
        limits = (float(finite.min()), float(finite.max()))
    im = ax.imshow(np.ma.masked_invalid(grid), cmap=cmap, aspect="auto",
                   vmin=None if limits is None else limits[0], vmax=None if limits is None else limits[1])
    ax.figure.colorbar(im, ax=ax, fraction=0.046)
    (col_name, cols), rows = ((names[1], values[1]), values[0]) if len(values) > 1 else ((names[0], values[0]), ())
    col_label, col_ticks = axis_labels(col_name, cols)
    ax.set_xticks(range(len(cols)), col_ticks, fontsize=7, rotation=45 if len(cols) > 4 else 0)
    ax.set_xlabel(col_label, fontsize=8)
    row_label, row_ticks = axis_labels(names[0], rows)
    ax.set_yticks(range(len(rows)), row_ticks, fontsize=7)
    ax.set_ylabel(row_label if len(names) > 1 else "", fontsize=8)
    for (i, j), x in np.ndenumerate(grid):
        r, g, b, _ = im.cmap(im.norm(x)) if np.isfinite(x) else (1.0, 1.0, 1.0, 1.0)
        ax.text(j, i, "—" if not np.isfinite(x) else f"{x:.3g}", ha="center", va="center", fontsize=7,
                color="black" if 0.299 * r + 0.587 * g + 0.114 * b > 0.5 else "white")
