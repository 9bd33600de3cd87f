"""The sweep's static description: :class:`SweepConfig`, its presets and row buckets.

A run folder's ``config.json`` is a :class:`SweepConfig` (:meth:`SweepConfig.to_json`,
:func:`read_sweep_config`). It lives outside :mod:`softpeg_jax.sweep` so that what
reads a run folder (:mod:`softpeg_jax.deploy`, the robot adapter) needs none of
the sweep's code.
"""

from __future__ import annotations

import dataclasses

from softpeg_jax.checkpoint import CheckpointError
from softpeg_jax.checks import check_count, check_flag, check_real
from softpeg_jax.design_grid import check_design, check_randomise, design_json, n_cells
from softpeg_jax.gp import GPFitConfig
from softpeg_jax.pilco.optimise import PolicyOptConfig
from softpeg_jax.names import LEARNED, VARIANTS
from softpeg_jax.trainer.train import START_MODES, TrainConfig


# the training block of config.json: TrainConfig fields the sweep sets, with these JSON names
_TRAIN_FIELDS = ("n_random_trials", "n_learning_trials", "n_basis", "saturation")
_OPT_FIELDS = ("n_steps", "learning_rate", "n_restarts", "optimiser")
# config.json of earlier versions kept these flat: (flat key, path in the training block)
_FLAT_KEYS = {"n_random_trials": ("n_random_trials",), "n_learning_trials": ("n_learning_trials",),
              "n_basis": ("n_basis",), "gp_restarts": ("gp", "n_restarts"), "gp_steps": ("gp", "n_steps"),
              "opt_restarts": ("opt", "n_restarts"), "opt_steps": ("opt", "n_steps"),
              "opt_learning_rate": ("opt", "learning_rate")}


def sweep_training(n_random_trials: int = 2, n_learning_trials: int = 20, n_basis: int = 10,
                   gp_restarts: int = 2, gp_steps: int = 100, opt_restarts: int = 2, opt_steps: int = 50,
                   opt_learning_rate: float = 0.05, control_hz: float = 20.0,
                   horizons: tuple[int, int, int] | None = None) -> TrainConfig:
    """The training settings of a sweep (:attr:`SweepConfig.train`) from its usual knobs.

    Args:
      n_random_trials, n_learning_trials: trials per session (paper: 2 and 20).
      n_basis: RBF basis functions H.
      gp_restarts, gp_steps: GP fit budget (:class:`~softpeg_jax.gp.GPFitConfig`).
      opt_restarts, opt_steps, opt_learning_rate: policy optimisation budget
        (:class:`~softpeg_jax.pilco.optimise.PolicyOptConfig`, Adam).
      control_hz: control rate of the MJX model, Hz (paper: 20 in simulation, 5 on the robot).
      horizons: T of fit, align, insertion (None: the primitives' 15, 10, 10).
    """
    return TrainConfig(
        n_random_trials=n_random_trials, n_learning_trials=n_learning_trials, n_basis=n_basis,
        horizons=horizons, env=peg_config_at(control_hz),
        gp=dataclasses.replace(GPFitConfig(), n_restarts=gp_restarts, n_steps=gp_steps),
        opt=dataclasses.replace(PolicyOptConfig(), n_restarts=opt_restarts, n_steps=opt_steps,
                                learning_rate=opt_learning_rate))


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """Static description of a sweep (serialised to ``config.json``).

    Attributes:
      primitives: learned primitives to train, in order.
      variants: dimensional variants to compare (``low`` = the paper's method).
      n_seeds: learning sessions per variant (paper: 30).
      protocol: 'direct' (each primitive from its own start distribution) or
        'sequential' (align starts where the learned fit ends, and so on).
      train: the training settings every session shares (trial counts, RBF
        size, GP and policy-optimisation budgets, control rate, horizons), a
        :class:`~softpeg_jax.trainer.train.TrainConfig` whose ``primitive``,
        ``variant`` and ``start`` each program sets (:meth:`train_config`);
        build it with :func:`sweep_training`.
      checkpoint_every: trials between checkpoints (0: only at the end of a primitive).
      row_buckets: the learning trials' GP fit and policy optimisation run on
        the first r rows of the buffer, for the smallest of ``row_buckets``
        equal steps r of the capacity (rounded up to the fused pair kernel's
        tile) that holds the rows filled so far: their cost follows the data,
        at the price of 2·V more programs to compile per extra bucket
        (:func:`row_buckets`). 1: always the whole capacity. Results equal
        to rounding.
      eval_runs: evaluation runs per session of the learned policies at the end.
      graph_runs: runs per session of the learned skill graph at the end (approach
        and contact designed, the session's learned fit, align and insertion, with
        the conditions and retries; needs all three primitives); 0: none.
      graph_retries: failed graph attempts retried from the pre-condition.
      seeds: master seeds. Each draws ``n_seeds`` sessions per variant; all
        ``n_sessions = n_seeds * len(seeds)`` train together (session ``i``
        belongs to ``seeds[i // n_seeds]``), and the report tests the
        comparison within each master seed too. A sweep of one master seed is
        the same, session for session, as that seed's part of a larger one.
      float64: compute in float64 (needs ``jax_enable_x64``; the CLI sets it).
      design: a grid of model parameters (:mod:`softpeg_jax.design_grid`:
        ``(name, values)`` pairs; the cells are the Cartesian product, the
        first name slowest); empty: every session runs the default model.
        Each cell has ``n_seeds * len(seeds)`` sessions per variant, with the
        same session keys in every cell; all ``n_sessions`` of every cell
        train together (session ``i`` belongs to cell ``i // sessions_per_cell``).
      randomise: domain randomisation, ``(name, (low, high))`` pairs of names not in
        ``design``: each session draws its own value of each name uniformly from
        [low, high] (:func:`~softpeg_jax.sweep.design.session_values`; session ``j``
        of a master seed draws the same values in every cell and variant).
        Every value is checked against the model's bounds and its measured stable
        range at ``control_hz`` (:data:`~softpeg_jax.design_grid.MEASURED_LIMITS`),
        as the design's are.
    """

    primitives: tuple[str, ...] = LEARNED
    variants: tuple[str, ...] = ("low", "full")
    n_seeds: int = 30
    protocol: str = "direct"
    train: TrainConfig = dataclasses.field(default_factory=sweep_training)
    checkpoint_every: int = 1
    row_buckets: int = 1
    eval_runs: int = 10
    graph_runs: int = 10
    graph_retries: int = 2
    seeds: tuple[int, ...] = (0,)
    float64: bool = True
    design: tuple = ()
    randomise: tuple = ()

    def __post_init__(self) -> None:
        for name in ("primitives", "variants"):
            names = getattr(self, name)
            if not isinstance(names, (tuple, list)) or not all(isinstance(n, str) for n in names):
                raise ValueError(f"SweepConfig.{name} must be a sequence of names such as "
                                 f"{('fit',) if name == 'primitives' else ('low', 'full')}, got {names!r}")
            object.__setattr__(self, name, tuple(names))
        if not self.primitives:
            raise ValueError("SweepConfig.primitives is empty")
        for p in self.primitives:
            if p not in LEARNED:
                raise ValueError(f"unknown primitive {p!r}; expected some of {LEARNED}")
        if len(set(self.primitives)) != len(self.primitives):
            raise ValueError(f"duplicate primitives in {self.primitives}")
        if self.protocol == "sequential":
            want = LEARNED[: len(self.primitives)]
            if tuple(self.primitives) != want:
                raise ValueError(
                    f"the sequential protocol learns primitives in order {want}, got {self.primitives}"
                )
        if not self.variants:
            raise ValueError("SweepConfig.variants is empty")
        for v in self.variants:
            if v not in VARIANTS:
                raise ValueError(f"unknown variant {v!r}; expected some of {VARIANTS}")
        if len(set(self.variants)) != len(self.variants):
            raise ValueError(f"duplicate variants in {self.variants}")
        if self.protocol not in START_MODES:
            raise ValueError(f"unknown protocol {self.protocol!r}; expected one of {START_MODES}")
        if not isinstance(self.train, TrainConfig):
            raise ValueError(f"SweepConfig.train must be a TrainConfig (see sweep_training), got {self.train!r}")
        if self.train.horizon is not None:
            raise ValueError("SweepConfig.train.horizon must be None: set per-primitive horizons "
                             "with TrainConfig.horizons")
        for name in ("n_seeds", "eval_runs", "row_buckets", "checkpoint_every", "graph_runs", "graph_retries"):
            low = 0 if name in ("checkpoint_every", "graph_runs", "graph_retries") else 1
            object.__setattr__(self, name, check_count(f"SweepConfig.{name}", getattr(self, name), low))
        # below 2**31: PRNGKey keeps 32 bits without x64 and the sweep adds offsets (seed + 10_000)
        seeds = self.seeds
        if not isinstance(seeds, (tuple, list)) or not seeds or not all(
                isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**31 for s in seeds):
            raise ValueError(f"SweepConfig.seeds must be a non-empty sequence of integers in [0, 2**31), "
                             f"got {seeds!r}")
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"duplicate master seeds in {tuple(seeds)}")
        object.__setattr__(self, "seeds", tuple(seeds))
        object.__setattr__(self, "float64", check_flag("SweepConfig.float64", self.float64))
        object.__setattr__(self, "design", check_design(self.design, self.control_hz))
        object.__setattr__(self, "randomise", check_randomise(self.randomise, self.control_hz, self.design))

    @property
    def sessions_per_cell(self) -> int:
        """Sessions per variant of one design cell: ``n_seeds`` for each master seed."""
        return self.n_seeds * len(self.seeds)

    @property
    def n_cells(self) -> int:
        """Cells of the design grid (1 without one)."""
        return n_cells(self.design)

    @property
    def n_sessions(self) -> int:
        """Sessions per variant, trained together: ``sessions_per_cell`` for each design cell."""
        return self.sessions_per_cell * self.n_cells

    @property
    def per_session_params(self) -> bool:
        """Whether every session has its own model parameters (a design grid or a randomisation)."""
        return bool(self.design or self.randomise)

    @property
    def n_random_trials(self) -> int:
        return self.train.n_random_trials

    @property
    def n_learning_trials(self) -> int:
        return self.train.n_learning_trials

    @property
    def control_hz(self) -> float:
        return self.train.env.control_hz

    def horizon(self, primitive: str) -> int:
        """T of ``primitive`` in this sweep (control steps)."""
        return self.train_config(primitive, self.variants[0]).T

    def train_config(self, primitive: str, variant: str) -> TrainConfig:
        """The :class:`TrainConfig` of one session of ``primitive`` / ``variant``."""
        return dataclasses.replace(self.train, primitive=primitive, variant=variant, start=self.protocol)

    def with_training(self, **knobs) -> "SweepConfig":
        """A copy whose training block has these :func:`sweep_training` knobs changed."""
        return dataclasses.replace(self, train=sweep_training(**{**training_knobs(self.train), **knobs}))

    def to_json(self) -> dict:
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in ("design", "randomise"):
                if v:  # written only when given: a plain sweep's config.json is as before
                    out[f.name] = design_json(v)
                continue
            out[f.name] = _train_json(v) if f.name == "train" else (list(v) if isinstance(v, tuple) else v)
        return out

    @classmethod
    def from_json(cls, data: dict) -> "SweepConfig":
        """The config of ``config.json``; a flat one (n_learning_trials, gp_steps, …
        at the top, from earlier versions) is read into the training block."""
        if not isinstance(data, dict):
            raise ValueError(f"expected a JSON object of sweep settings, got {type(data).__name__}")
        data = dict(data)
        data.pop("session_params", None)  # the randomisation's draws, a record (derived from randomise)
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - fields - set(_FLAT_KEYS) - {"seed"}
        if unknown:
            raise ValueError(f"unknown sweep config keys {sorted(unknown)}")
        if "seed" in data:  # one master seed, as earlier versions wrote it
            if "seeds" in data:
                raise ValueError("sweep config has both 'seed' and 'seeds'")
            data["seeds"] = [data.pop("seed")]
        train = data.pop("train", None)
        flat = {k: data.pop(k) for k in list(data) if k in _FLAT_KEYS}
        if train is not None and flat:
            raise ValueError(f"sweep config has both a training block and the flat keys {sorted(flat)}")
        if train is None:
            train = _train_json(sweep_training())
            for k, v in flat.items():
                *path, leaf = _FLAT_KEYS[k]
                node = train
                for part in path:
                    node = node[part]
                node[leaf] = v
        kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in data.items()}
        return cls(train=_train_from_json(train), **kw)


def read_sweep_config(run) -> SweepConfig:
    """The :class:`SweepConfig` of the :class:`~softpeg_jax.checkpoint.RunFolder` ``run``
    (CheckpointError if its config.json is not a valid one)."""
    try:
        return SweepConfig.from_json(run.read_config())
    except (ValueError, TypeError) as e:
        raise CheckpointError(f"{run.config_path} is not a valid sweep config: {e}") from e


def peg_config_at(control_hz: float):
    """The default :class:`~softpeg_jax.envs.PegConfig` at ``control_hz``: its physics
    timestep is the longest of at most the default's that divides the control period."""
    import math

    from softpeg_jax.envs import PegConfig

    if control_hz == PegConfig.control_hz:
        return PegConfig()
    hz = check_real("control_hz", control_hz, low=0)
    substeps = math.ceil(1.0 / (hz * PegConfig.timestep) - 1e-9)
    return PegConfig(control_hz=hz, timestep=1.0 / (hz * substeps))


def training_knobs(train: TrainConfig) -> dict:
    """The :func:`sweep_training` arguments that rebuild ``train``."""
    return dict(n_random_trials=train.n_random_trials, n_learning_trials=train.n_learning_trials,
                n_basis=train.n_basis, gp_restarts=train.gp.n_restarts, gp_steps=train.gp.n_steps,
                opt_restarts=train.opt.n_restarts, opt_steps=train.opt.n_steps,
                opt_learning_rate=train.opt.learning_rate, control_hz=train.env.control_hz,
                horizons=train.horizons)


def _train_json(train: TrainConfig) -> dict:
    """The training block of config.json (GP settings whole; the optimiser's budget;
    the model's control rate; the horizons by primitive)."""
    out = {k: getattr(train, k) for k in _TRAIN_FIELDS}
    out["control_hz"] = train.env.control_hz
    out["horizons"] = {p: dataclasses.replace(train, primitive=p).T for p in LEARNED}
    out["gp"] = dataclasses.asdict(train.gp)
    out["opt"] = {k: getattr(train.opt, k) for k in _OPT_FIELDS}
    return out


def _train_from_json(block: dict) -> TrainConfig:
    if not isinstance(block, dict):
        raise ValueError(f"the training block must be a JSON object, got {block!r}")
    known = set(_TRAIN_FIELDS) | {"control_hz", "horizons", "gp", "opt"}
    unknown = set(block) - known
    if unknown:
        raise ValueError(f"unknown training settings {sorted(unknown)}")
    horizons = block.get("horizons")
    if horizons is not None:
        if not isinstance(horizons, dict) or set(horizons) != set(LEARNED):
            raise ValueError(f"training horizons must name {list(LEARNED)}, got {horizons!r}")
        horizons = tuple(horizons[p] for p in LEARNED)
        defaults = tuple(TrainConfig(primitive=p).T for p in LEARNED)
        horizons = None if horizons == defaults else horizons
    gp, opt = block.get("gp", {}), block.get("opt", {})
    if not isinstance(gp, dict) or not isinstance(opt, dict):
        raise ValueError("the training block's gp and opt must be JSON objects")
    bad_opt = set(opt) - set(_OPT_FIELDS)
    if bad_opt:
        raise ValueError(f"unknown policy optimisation settings {sorted(bad_opt)}")
    return TrainConfig(
        horizons=horizons, env=peg_config_at(block.get("control_hz", 20.0)),
        gp=GPFitConfig(**gp), opt=dataclasses.replace(PolicyOptConfig(), **opt),
        **{k: block[k] for k in _TRAIN_FIELDS if k in block})


def row_buckets(capacity: int, n_buckets: int, tile: int = 32) -> tuple[int, ...]:
    """The row counts r < ``capacity`` of :attr:`SweepConfig.row_buckets`: ``k/n`` of
    the capacity for k = 1..n-1, rounded up to a multiple of ``tile`` (no padding
    in the fused pair kernel), ascending, without repeats."""
    rows = {-(-k * capacity // (n_buckets * tile)) * tile for k in range(1, n_buckets)}
    return tuple(sorted(r for r in rows if r < capacity))


PRESETS: dict[str, SweepConfig] = {
    "paper": SweepConfig(row_buckets=2),
    "quick": SweepConfig(
        n_seeds=4, eval_runs=4,
        train=sweep_training(n_learning_trials=5, gp_restarts=1, gp_steps=60, opt_restarts=1, opt_steps=30),
    ),
    # the paper's real-robot protocol (Sec. V-B) in simulation: 5 Hz control, positions only,
    # T = 10 / 10 / 15, 1 random + 5 learning trials, each primitive learned after the earlier ones
    "robot": SweepConfig(
        variants=("low_pos", "full_pos"), n_seeds=10, protocol="sequential", eval_runs=10,
        train=sweep_training(n_random_trials=1, n_learning_trials=5, control_hz=5.0, horizons=(10, 10, 15)),
    ),
}

