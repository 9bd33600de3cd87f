"""What a policy folder holds, and its policies, for ``softpeg robot run`` / ``learn --run``.

Two kinds of folder deploy:

- a **training run** (``softpeg sweep --out``): ``config.json`` with the sweep
  settings. The training settings the robot needs are ``config["train"]``:
  ``"control_hz"`` (float, Hz) and ``"horizons"`` ({primitive: T}); a folder
  without ``"train"`` was trained at :data:`DEFAULT_SWEEP_HZ` with the
  primitives' default horizons (:data:`DEFAULT_HORIZONS`).
  ``config["variants"]`` lists the variants trained.
- a **robot learning session** (``softpeg robot learn --out``):
  ``<primitive>/learn.json`` per learned primitive (its ``control_hz``, absent
  in older sessions: :data:`DEFAULT_LEARN_HZ`; its config's ``horizon`` and
  ``variant``) and ``policy_NNN.npz`` files.

:func:`read_run_settings` reads either without jax;
:mod:`softpeg_jax.robot.policies` restores their compiled policies.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from softpeg_jax.names import LEARNED

#: rate of a training run folder that does not record one (the simulator's default), Hz
DEFAULT_SWEEP_HZ = 20.0
#: rate of a robot learning session that does not record one (``robot learn``'s default), Hz
DEFAULT_LEARN_HZ = 5.0
#: T of each learned primitive when a folder does not record one (``PRIMITIVES[p].horizon``)
DEFAULT_HORIZONS = {"fit": 15, "align": 10, "insertion": 10}
LEARN_FILE = "learn.json"
SWEEP_CONFIG = "config.json"


@dataclass(frozen=True)
class RunSettings:
    """The training settings of a policy folder.

    Attributes:
      kind: 'sweep' (a training run) or 'learn' (a robot learning session).
      control_hz: rate the policies were trained at (Hz).
      horizons: {primitive: T} (steps).
      variants: the variants trained (for 'learn': those of its sessions).
      primitives: the learned primitives the folder has policies for.
    """

    kind: str
    control_hz: float
    horizons: dict
    variants: tuple
    primitives: tuple


def _bad(path, what: str) -> ValueError:
    return ValueError(f"{path}: {what}")


def _rate(value, path, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise _bad(path, f"{key} must be a number of Hz > 0, got {value!r}")
    return float(value)


def _horizon(value, path, key: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise _bad(path, f"{key} must be an integer >= 1, got {value!r}")
    return int(value)


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise _bad(path, f"unreadable or corrupt ({e})") from None


def is_learn_folder(run_dir) -> bool:
    """True if ``run_dir`` holds a ``softpeg robot learn`` session (any ``<primitive>/learn.json``)."""
    return any((Path(run_dir) / p / LEARN_FILE).is_file() for p in LEARNED)


def read_run_settings(run_dir) -> RunSettings:
    """The training settings of a training run folder or a robot learning session.

    Args:
      run_dir: the folder.

    Returns:
      :class:`RunSettings` (defaults filled in for older folders).

    Raises:
      FileNotFoundError: ``run_dir`` does not exist.
      ValueError: neither kind of folder, or a setting of the wrong type.
    """
    d = Path(run_dir)
    if not d.is_dir():
        raise FileNotFoundError(f"run folder {run_dir} does not exist")
    cfg_path = d / SWEEP_CONFIG
    if cfg_path.is_file():
        config = _read_json(cfg_path)
        if not isinstance(config, dict):
            raise _bad(cfg_path, "expected a JSON object of sweep settings")
        train = config.get("train", {})
        if not isinstance(train, dict):
            raise _bad(cfg_path, f"'train' must be an object, got {train!r}")
        hz = _rate(train.get("control_hz", DEFAULT_SWEEP_HZ), cfg_path, "train.control_hz")
        given = train.get("horizons", {})
        if not isinstance(given, dict):
            raise _bad(cfg_path, f"train.horizons must be an object, got {given!r}")
        horizons = {**DEFAULT_HORIZONS, **{p: _horizon(t, cfg_path, f"train.horizons.{p}") for p, t in given.items()}}
        variants = config.get("variants", ["low", "full"])
        prims = config.get("primitives", list(LEARNED))
        if not (isinstance(variants, list) and all(isinstance(v, str) for v in variants)):
            raise _bad(cfg_path, f"'variants' must be a list of names, got {variants!r}")
        if not (isinstance(prims, list) and all(isinstance(v, str) for v in prims)):
            raise _bad(cfg_path, f"'primitives' must be a list of names, got {prims!r}")
        return RunSettings("sweep", hz, horizons, tuple(variants), tuple(prims))
    if is_learn_folder(d):
        rates, horizons, variants, prims = {}, dict(DEFAULT_HORIZONS), [], []
        for p in LEARNED:
            path = d / p / LEARN_FILE
            if not path.is_file():
                continue
            meta = _read_json(path)
            cfg = meta.get("config") if isinstance(meta, dict) else None
            if not isinstance(cfg, dict):
                raise _bad(path, "no 'config' object: not a robot learning session")
            rates[p] = _rate(meta.get("control_hz", DEFAULT_LEARN_HZ), path, "control_hz")
            if "horizon" in cfg:
                horizons[p] = _horizon(cfg["horizon"], path, "config.horizon")
            v = cfg.get("variant")
            if not isinstance(v, str):
                raise _bad(path, f"config.variant must be a name, got {v!r}")
            if v not in variants:
                variants.append(v)
            if any(f.name.startswith("policy_") and f.suffix == ".npz" for f in (d / p).iterdir()):
                prims.append(p)
        if len(set(rates.values())) > 1:
            raise _bad(d, f"its primitives were learned at different rates {rates} (Hz)")
        return RunSettings("learn", next(iter(rates.values())), horizons, tuple(variants), tuple(prims))
    raise ValueError(f"{run_dir} is neither a training run folder (no {SWEEP_CONFIG}, from softpeg sweep --out) "
                     f"nor a robot learning session (no <primitive>/{LEARN_FILE}, from softpeg robot learn --out)")


def choose_variant(settings: RunSettings, position_only: bool | None) -> str:
    """The low-dimensional variant to deploy.

    Args:
      settings: the folder's settings.
      position_only: True / False as asked for on the command line, None: choose
        (``low`` if trained, else ``low_pos``).

    Returns:
      'low' or 'low_pos'.

    Raises:
      ValueError: the variant asked for (or any low-dimensional one) was not trained.
    """
    have = settings.variants
    if position_only is None:
        for v in ("low", "low_pos"):
            if v in have:
                return v
        raise ValueError(f"the folder has no low-dimensional policies to deploy (variants {list(have)}; "
                         "the robot runs low or low_pos)")
    want = "low_pos" if position_only else "low"
    if want not in have:
        flag = "--position-only" if position_only else "--no-position-only"
        raise ValueError(f"{flag} needs the {want} variant, but the folder trained {list(have)}"
                         f" (drop {flag})")
    return want
