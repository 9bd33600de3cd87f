"""A grid of model parameters to train a sweep over: the wrist design study.

A *design* is an ordered tuple of ``(name, values)`` pairs, e.g.
``(("wrist_rot_stiffness", (0.2, 0.4, 0.8)), ("clearance", (2.5e-4, 1e-3)))``;
its *cells* are the Cartesian product of the value lists, the first name
varying slowest (:func:`grid_cells`). Every name sets part of
:class:`~softpeg_jax.envs.model.PegParams` (:data:`DESIGN_PARAMS`); the other
fields keep :func:`~softpeg_jax.envs.model.default_params`' values.

Every value must also lie in the range where the model was measured to work
(:data:`MEASURED_LIMITS`, docs/model.md "Measured limits"), at the sweep's
control rate: :func:`check_limit`.

This module is plain Python (the command-line parser imports it); the model's
own bounds (:func:`~softpeg_jax.envs.model.validate_params`) are checked by
:func:`check_design` through a lazy import.
"""

from __future__ import annotations

import itertools
import math
import numbers
from typing import NamedTuple


class DesignParam(NamedTuple):
    """Where a design name lives in PegParams: ``field[index]`` (``index`` None: a
    scalar field; a tuple: several entries set to the same value), its unit and label."""

    field: str
    index: tuple[int, ...] | None
    unit: str
    label: str


#: the names a grid may vary (units SI)
DESIGN_PARAMS: dict[str, DesignParam] = {
    "wrist_lin_stiffness": DesignParam("wrist_stiffness", (0, 1), "N/m", "wrist y/z stiffness"),
    "wrist_rot_stiffness": DesignParam("wrist_stiffness", (2,), "N·m/rad", "wrist rotational stiffness"),
    "wrist_lin_damping": DesignParam("wrist_damping", (0, 1), "N·s/m", "wrist y/z damping"),
    "wrist_rot_damping": DesignParam("wrist_damping", (2,), "N·m·s/rad", "wrist rotational damping"),
    "clearance": DesignParam("clearance", None, "m", "clearance"),
    "friction": DesignParam("friction", None, "", "friction coefficient"),
    "peg_width": DesignParam("peg_width", None, "m", "peg width"),
}

Design = tuple[tuple[str, tuple[float, ...]], ...]

#: The model's measured stable ranges, ``{name: {control rate Hz: (low, high)}}`` (SI units
#: of :data:`DESIGN_PARAMS`): the scripted skill graph inserts 16/16 runs (hole jittered
#: ±3 mm, the other parameters at their defaults) at both ends
#: (``python -m benchmarks.clearance_limits [--stiffness] --hz HZ``; docs/model.md
#: "Measured limits"). Names not listed have only the model's bounds.
MEASURED_LIMITS: dict[str, dict[float, tuple[float, float]]] = {
    "clearance": {20.0: (5e-5, 1e-3), 5.0: (3.5e-5, 1e-3)},
    "wrist_rot_stiffness": {20.0: (0.05, 3.2), 5.0: (0.4, 3.2)},
    "wrist_lin_stiffness": {20.0: (500.0, 4000.0), 5.0: (250.0, 2000.0)},
}


def measured_range(name: str, control_hz: float) -> tuple[float, float, str] | None:
    """``(low, high, where)``: the measured stable range of design parameter ``name`` at
    ``control_hz`` (Hz) and a text naming the rate(s) it was measured at; at a rate
    not measured, the range every measured rate shares. None for a name without one."""
    rows = MEASURED_LIMITS.get(name)
    if not rows:
        return None
    if float(control_hz) in rows:
        low, high = rows[float(control_hz)]
        return low, high, f"measured at {control_hz:g} Hz"
    rates = ", ".join(f"{hz:g}" for hz in sorted(rows))
    low, high = max(r[0] for r in rows.values()), min(r[1] for r in rows.values())
    return low, high, f"measured at {rates} Hz (none at {control_hz:g} Hz: the range they share)"


def check_limit(name: str, value: float, control_hz: float, what: str = "design parameter") -> float:
    """``value`` if it lies in ``name``'s measured stable range at ``control_hz``
    (:func:`measured_range`); ValueError naming the parameter, the value, the range and
    the control rate otherwise."""
    found = measured_range(name, control_hz)
    if found is not None and not found[0] <= value <= found[1]:
        low, high, where = found
        unit = DESIGN_PARAMS[name].unit
        raise ValueError(f"{what} {name}={value:g} {unit} is outside the model's stable range "
                         f"[{low:g}, {high:g}] {unit} {where} (docs/model.md \"Measured limits\")")
    return value


def parse_vary(text: str) -> tuple[str, tuple[float, ...]]:
    """``"NAME=V1,V2,..."`` (one ``--vary`` flag) -> ``(NAME, (V1, V2, ...))``.

    Raises ValueError naming the problem: no ``=``, an unknown name, an empty
    or unparsable value, a non-finite value, a repeated value. (The model's
    bounds are :func:`check_design`'s.)"""
    if not isinstance(text, str) or "=" not in text:
        raise ValueError(f"--vary takes NAME=V1,V2,... (NAME one of {', '.join(DESIGN_PARAMS)}), got {text!r}")
    name, _, rest = text.partition("=")
    name = name.strip()
    check_name(name)
    items = [t.strip() for t in rest.split(",")]
    if not rest.strip() or any(not t for t in items):
        raise ValueError(f"--vary {name}: expected a comma-separated list of numbers, got {rest!r}")
    values = []
    for t in items:
        try:
            values.append(float(t))
        except ValueError:
            raise ValueError(f"--vary {name}: {t!r} is not a number") from None
    return name, check_values(name, values)


def check_name(name) -> str:
    """``name`` if it is one of :data:`DESIGN_PARAMS`; ValueError otherwise."""
    if name not in DESIGN_PARAMS:
        raise ValueError(f"unknown design parameter {name!r}; expected one of {', '.join(DESIGN_PARAMS)}")
    return name


def check_values(name: str, values) -> tuple[float, ...]:
    """The values of one design name as floats: a non-empty sequence of finite real
    numbers (not bools), none repeated; ValueError naming ``name`` otherwise."""
    if isinstance(values, (str, bytes)) or not hasattr(values, "__len__") or len(values) == 0:
        raise ValueError(f"design parameter {name}: expected a non-empty list of numbers, got {values!r}")
    out = []
    for v in values:
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(float(v)):
            raise ValueError(f"design parameter {name}: values must be finite numbers, got {v!r}")
        out.append(float(v))
    if len(set(out)) != len(out):
        raise ValueError(f"design parameter {name}: repeated value in {out}")
    return tuple(out)


def check_design(design, control_hz: float = 20.0) -> Design:
    """A design (a sequence of ``(name, values)`` pairs; empty: no grid) checked and
    normalised to a tuple of ``(name, tuple of floats)``.

    Raises ValueError for a malformed entry, an unknown name, the same name twice,
    non-finite or repeated values, a cell the model refuses (its parameter set
    fails :func:`~softpeg_jax.envs.model.validate_params`, e.g. a stiffness or
    clearance <= 0), or a value outside the measured stable range at
    ``control_hz`` (Hz; :func:`check_limit`), naming the parameter."""
    out = [(name, check_values(name, raw)) for name, raw in _named_entries(design, "design", "values")]
    for name, values in out:
        for v in values:
            check_value(name, v, control_hz)
    return tuple(out)


def _named_entries(entries, what: str, form: str, taken=()) -> list:
    """``[(name, raw), ...]`` of a sequence of ``(name, raw)`` pairs (a design or a
    randomisation, ``what``; ``form`` names the second item): ValueError for a malformed
    entry, an unknown name or one given twice (or among ``taken``)."""
    if isinstance(entries, (str, bytes)) or not isinstance(entries, (tuple, list)):
        raise ValueError(f"a {what} is a sequence of (name, {form}) pairs, got {entries!r}")
    out, seen = [], set(taken)
    for entry in entries:
        if isinstance(entry, (str, bytes)) or not isinstance(entry, (tuple, list)) or len(entry) != 2:
            raise ValueError(f"a {what} entry is a (name, {form}) pair, got {entry!r}")
        name = check_name(entry[0])
        if name in seen:
            raise ValueError(f"design parameter {name} is given twice"
                             + (" (each name is either varied over the grid or randomised)" if taken else ""))
        seen.add(name)
        out.append((name, entry[1]))
    return out


def check_value(name: str, value: float, control_hz: float, what: str = "design parameter") -> float:
    """``value`` of design parameter ``name`` if the model takes it (its bounds, then the
    measured range at ``control_hz``, Hz); ValueError naming both otherwise."""
    from softpeg_jax.envs.model import default_params, validate_params

    try:
        validate_params(set_param(default_params(), name, value))
    except ValueError as e:
        raise ValueError(f"{what} {name}={value:g} is refused by the model: {e}") from None
    return check_limit(name, value, control_hz, what)


def set_param(params, name: str, value):
    """``params`` with design parameter ``name`` set to ``value``: one PegParams set and a
    number, or parameters with a leading session axis (N,) and a number or (N,) values."""
    import jax.numpy as jnp

    spec = DESIGN_PARAMS[check_name(name)]
    leaf = jnp.asarray(getattr(params, spec.field))
    value = jnp.asarray(value, leaf.dtype)
    if spec.index is None:
        new = jnp.broadcast_to(value, leaf.shape)
    else:
        new = leaf.at[..., jnp.asarray(spec.index)].set(value[..., None])
    return params.replace(**{spec.field: new})


def n_cells(design: Design) -> int:
    """Cells of the grid (1 without a design)."""
    return math.prod(len(values) for _, values in design)


def grid_cells(design: Design) -> list[dict[str, float]]:
    """The grid's cells in order, each ``{name: value}`` (the first name slowest);
    ``[{}]`` without a design."""
    names = [n for n, _ in design]
    return [dict(zip(names, combo)) for combo in itertools.product(*(values for _, values in design))]


def cell_params(base, cell: dict[str, float]):
    """``base`` (one PegParams set) with a cell's values set."""
    for name, value in cell.items():
        base = set_param(base, name, value)
    return base


def design_json(design) -> list:
    """config.json's ``design`` (``[[name, [values...]], ...]``) or ``randomise``
    (``[[name, [low, high]], ...]``)."""
    return [[name, list(values)] for name, values in design]


def cell_label(cell: dict[str, float]) -> str:
    """``"wrist_rot_stiffness=0.4, clearance=0.00025"`` (``"default parameters"`` for ``{}``)."""
    return ", ".join(f"{n}={v:g}" for n, v in cell.items()) or "default parameters"


Randomise = tuple[tuple[str, tuple[float, float]], ...]


def parse_randomise(text: str) -> tuple[str, tuple[float, float]]:
    """``"NAME=LOW:HIGH"`` (one ``--randomise`` flag) -> ``(NAME, (LOW, HIGH))``; ValueError
    naming the problem (no ``=`` or ``:``, an unknown name, a value that is not a finite
    number, LOW > HIGH). The model's bounds and limits are :func:`check_randomise`'s."""
    if not isinstance(text, str) or "=" not in text or ":" not in text.partition("=")[2]:
        raise ValueError(f"--randomise takes NAME=LOW:HIGH (NAME one of {', '.join(DESIGN_PARAMS)}), got {text!r}")
    name, _, rest = text.partition("=")
    name = check_name(name.strip())
    ends = []
    for t in rest.split(":", 1):
        try:
            ends.append(float(t))
        except ValueError:
            raise ValueError(f"--randomise {name}: {t.strip()!r} is not a number") from None
    return name, _check_interval(name, ends)


def _check_interval(name: str, ends) -> tuple[float, float]:
    """``(low, high)`` as floats: two finite numbers, low <= high; ValueError naming ``name``."""
    if isinstance(ends, (str, bytes)) or not hasattr(ends, "__len__") or len(ends) != 2:
        raise ValueError(f"randomised parameter {name}: expected (LOW, HIGH), got {ends!r}")
    low, high = check_values(name, ends) if ends[0] != ends[1] else check_values(name, ends[:1]) * 2
    if low > high:
        raise ValueError(f"randomised parameter {name}: LOW {low:g} > HIGH {high:g}")
    return low, high


def check_randomise(randomise, control_hz: float = 20.0, design: Design = ()) -> Randomise:
    """A domain randomisation (a sequence of ``(name, (low, high))`` pairs; empty: none)
    checked and normalised to a tuple of ``(name, (low, high))`` floats.

    Raises ValueError for a malformed entry, an unknown name, the same name twice or
    in ``design`` too (a name is either a grid's or randomised), LOW > HIGH, or an end
    the model refuses or outside the measured range at ``control_hz`` (Hz; every value
    between the ends is then inside too), naming the parameter."""
    out = [(name, _check_interval(name, raw))
           for name, raw in _named_entries(randomise, "randomisation", "(low, high)", [n for n, _ in design])]
    for name, ends in out:
        for v in ends:
            check_value(name, v, control_hz, "randomised parameter")
    return tuple(out)

