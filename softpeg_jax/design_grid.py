"""A grid of model parameters to train a sweep over: the wrist design study.

A *design* is an ordered tuple of ``(name, values)`` pairs, e.g.
``(("wrist_rot_stiffness", (0.2, 0.4, 0.8)), ("clearance", (2.5e-4, 1e-3)))``;
its *cells* are the Cartesian product of the value lists, the first name
varying slowest (:func:`grid_cells`). Every name sets part of
:class:`~softpeg_jax.envs.model.PegParams` (:data:`DESIGN_PARAMS`); the other
fields keep :func:`~softpeg_jax.envs.model.default_params`' values.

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


def check_design(design) -> Design:
    """A design (a sequence of ``(name, values)`` pairs; empty: no grid) checked and
    normalised to a tuple of ``(name, tuple of floats)``.

    Raises ValueError for a malformed entry, an unknown name, the same name twice,
    non-finite or repeated values, or a cell the model refuses (its parameter set
    fails :func:`~softpeg_jax.envs.model.validate_params`, e.g. a stiffness or
    clearance <= 0), naming the parameter."""
    if isinstance(design, (str, bytes)) or not isinstance(design, (tuple, list)):
        raise ValueError(f"a design is a sequence of (name, values) pairs, got {design!r}")
    out, seen = [], set()
    for entry in design:
        if isinstance(entry, (str, bytes)) or not isinstance(entry, (tuple, list)) or len(entry) != 2:
            raise ValueError(f"a design entry is a (name, values) pair, got {entry!r}")
        name = check_name(entry[0])
        if name in seen:
            raise ValueError(f"design parameter {name} is given twice")
        seen.add(name)
        out.append((name, check_values(name, entry[1])))
    out = tuple(out)
    if out:
        _check_model_bounds(out)
    return out


def _check_model_bounds(design: Design) -> None:
    """ValueError naming the design parameter whose values the model refuses."""
    from softpeg_jax.envs.model import default_params, validate_params

    for name, values in design:
        for v in values:
            try:
                validate_params(set_param(default_params(), name, v))
            except ValueError as e:
                raise ValueError(f"design parameter {name}={v:g} is refused by the model: {e}") from None


def set_param(params, name: str, value: float):
    """``params`` (one PegParams set) with design parameter ``name`` set to ``value``."""
    import jax.numpy as jnp

    spec = DESIGN_PARAMS[check_name(name)]
    leaf = jnp.asarray(getattr(params, spec.field))
    new = leaf.at[jnp.asarray(spec.index)].set(value) if spec.index is not None else jnp.full_like(leaf, value)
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


def design_json(design: Design) -> list:
    """config.json's ``design``: ``[[name, [values...]], ...]``."""
    return [[name, list(values)] for name, values in design]


def cell_label(cell: dict[str, float]) -> str:
    """``"wrist_rot_stiffness=0.4, clearance=0.00025"`` (``"default parameters"`` for ``{}``)."""
    return ", ".join(f"{n}={v:g}" for n, v in cell.items()) or "default parameters"
