"""The static description of a learning session: :class:`TrainConfig` and the variants' dims."""

from __future__ import annotations

import dataclasses

from softpeg_jax.checks import check_count
from softpeg_jax.dims import DimSelection
from softpeg_jax.names import LEARNED, VARIANTS
from softpeg_jax.envs.model import PegConfig
from softpeg_jax.envs.primitives import PRIMITIVES
from softpeg_jax.gp.fit import GPFitConfig
from softpeg_jax.pilco.optimise import PolicyOptConfig
from softpeg_jax.policy import PolicySpec


START_MODES = ("direct", "sequential")
_N_POSITIONS = 3  # obs = [y, z, α | ẏ, ż, α̇]
#: floor of the start distribution's std estimated from observed starts, per obs dim
#: [y, z, α, ẏ, ż, α̇] (m, m, rad, m/s, m/s, rad/s): 0.1 mm, 1 mrad, 0.1 mm/s, 1 mrad/s
START_STD_FLOOR = (1e-4, 1e-4, 1e-3, 1e-4, 1e-4, 1e-3)


# --------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Static description of one learning session (shapes, counts, budgets).

    Attributes:
      primitive: 'fit' | 'align' | 'insertion'.
      variant: 'low' | 'full' | 'low_pos' | 'full_pos' (see module doc).
      n_random_trials: trials with uniform random actions before learning (paper: 2).
      n_learning_trials: PILCO trials (paper: 20).
      horizon: control steps per trial; ``None`` takes ``horizons``.
      horizons: T of fit, align and insertion (a sweep's setting, also the
        earlier primitives' T under the sequential protocol); ``None`` takes
        the primitives' own (15/10/10 at 20 Hz, Sec. V-A).
      n_basis: RBF policy basis functions H.
      saturation: 'sin' (the paper's u_max·sin) | 'sin3' (9/8 sin x + 1/8 sin 3x).
      start: 'direct' (reset straight to the primitive's start distribution) or
        'sequential' (run the earlier primitives' learned policies first).
      gp, opt: GP fitting and policy optimisation budgets
        (``gp=GPFitConfig(sparse=SparseGPConfig(...))``: VFE or FITC dynamics
        with M inducing inputs, :mod:`softpeg_jax.gp.sparse`).
      env: the MJX model's static configuration (control rate, substeps).
    """

    primitive: str = "fit"
    variant: str = "low"
    n_random_trials: int = 2
    n_learning_trials: int = 20
    horizon: int | None = None
    horizons: tuple[int, int, int] | None = None
    n_basis: int = 10
    saturation: str = "sin"
    start: str = "direct"
    gp: GPFitConfig = dataclasses.field(default_factory=GPFitConfig)
    opt: PolicyOptConfig = dataclasses.field(default_factory=PolicyOptConfig)
    env: PegConfig = dataclasses.field(default_factory=PegConfig)

    def __post_init__(self) -> None:
        if self.primitive not in LEARNED:
            raise ValueError(
                f"unknown primitive {self.primitive!r}; learned primitives are {LEARNED}"
            )
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown variant {self.variant!r}; expected one of {VARIANTS}")
        if self.start not in START_MODES:
            raise ValueError(f"unknown start mode {self.start!r}; expected one of {START_MODES}")
        for name in ("n_random_trials", "n_learning_trials", "n_basis"):
            low = 1 if name != "n_learning_trials" else 0
            object.__setattr__(self, name, check_count(f"TrainConfig.{name}", getattr(self, name), low))
        if self.horizon is not None:
            object.__setattr__(self, "horizon", check_count("TrainConfig.horizon", self.horizon))
        if self.horizons is not None:
            if not isinstance(self.horizons, (tuple, list)) or len(self.horizons) != len(LEARNED):
                raise ValueError(f"TrainConfig.horizons must be the T of {LEARNED}, "
                                 f"got {self.horizons!r}")
            object.__setattr__(self, "horizons", tuple(
                check_count(f"TrainConfig.horizons[{p}]", h) for p, h in zip(LEARNED, self.horizons)))
        if self.saturation not in ("sin", "sin3"):
            raise ValueError(f"unknown saturation {self.saturation!r}; expected 'sin' or 'sin3'")

    @property
    def spec(self):
        """The primitive's :class:`PrimitiveSpec` (data: dims, T, target, W, bounds)."""
        return PRIMITIVES[self.primitive]

    @property
    def T(self) -> int:
        if self.horizon is not None:
            return self.horizon
        if self.horizons is not None:
            return self.horizons[LEARNED.index(self.primitive)]
        return int(self.spec.horizon)

    @property
    def n_trials(self) -> int:
        return self.n_random_trials + self.n_learning_trials

    @property
    def capacity(self) -> int:
        """Rows of the transition buffer: every transition the session will record."""
        return self.n_trials * self.T

    @property
    def dims(self) -> DimSelection:
        return variant_dims(self.primitive, self.variant)

    @property
    def policy_spec(self) -> PolicySpec:
        return make_policy_spec(self)

    def previous_primitives(self) -> tuple[str, ...]:
        """The learned primitives run before this one under ``start='sequential'``."""
        if self.start == "direct":
            return ()
        return LEARNED[: LEARNED.index(self.primitive)]


def variant_dims(primitive: str, variant: str) -> DimSelection:
    """State/action indices of ``variant`` for ``primitive``, into the full obs/action."""
    if primitive not in PRIMITIVES:
        raise ValueError(f"unknown primitive {primitive!r}; known: {tuple(PRIMITIVES)}")
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; expected one of {VARIANTS}")
    spec = PRIMITIVES[primitive]
    base = variant.split("_")[0]
    state_idx = tuple(spec.low_state_idx if base == "low" else spec.full_state_idx)
    action_idx = tuple(spec.low_action_idx if base == "low" else spec.full_action_idx)
    if variant.endswith("_pos"):
        state_idx = tuple(i for i in state_idx if i < _N_POSITIONS)
    return DimSelection(state_idx=state_idx, action_idx=action_idx)


def make_policy_spec(config: TrainConfig) -> PolicySpec:
    """The RBF policy of ``config``: H basis functions over the variant's state dims."""
    dims = config.dims
    spec = config.spec
    u_max = tuple(float(spec.action_high[i]) for i in dims.action_idx)
    return PolicySpec(
        kind="rbf",
        state_dim=len(dims.state_idx),
        action_dim=len(dims.action_idx),
        n_basis=config.n_basis,
        u_max=u_max,
        saturation=config.saturation,
    )
