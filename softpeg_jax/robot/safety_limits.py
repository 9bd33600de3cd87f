"""The limits of the safety layer (:class:`SafetyConfig`) and the checks of a pose against them.

:class:`SafetyConfig` refuses limits that would void the guarantees of
:class:`~.safety.SafeRobot`: a non-finite or non-positive limit (a NaN
``v_max`` would pass NaN commands on), a control period over
:data:`MAX_PERIOD_S` or a watchdog limit over :data:`MAX_STALE_S`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .interface import ConfigError, Pose


# Bounds on the timing limits: a slower control loop, or a watchdog that waits
# longer than this, would not protect the arm (a typo such as --rate 1e-3).
MAX_PERIOD_S = 5.0
MAX_STALE_S = 10.0


def _show(v) -> str:
    vals = np.asarray(v, dtype=np.float64).ravel()
    return ",".join(f"{x:g}" for x in vals)


@dataclass(frozen=True)
class SafetyConfig:
    """The limits of :class:`SafeRobot`. A bad value raises
    :class:`~.interface.ConfigError` naming the setting (``field``)."""

    period: float = 0.2  # control period (s); 5 Hz as on the paper's UR5
    v_max: tuple[float, float] = (0.03, 0.03)  # m/s per axis (ydot, zdot)
    a_max: tuple[float, float] = (0.3, 0.3)  # m/s^2 per axis
    # workspace box in the task frame, (y, z, alpha) low / high
    box_low: tuple[float, float, float] = (-0.06, -0.03, -0.8)
    box_high: tuple[float, float, float] = (0.06, 0.10, 0.8)
    # 3 periods: one dropped mocap frame (a gap of 2 periods) leaves one period of margin
    stale_periods: float = 3.0
    servo_gain: float = 2.0
    servo_tol: float = 1e-3
    # a command changes by at most this fraction of v_max per step, whatever the rate (at
    # 5 Hz a_max * period = 0.06 m/s would allow a full reversal in one step): from rest to
    # v_max takes 2 steps, a reversal 3
    max_step_fraction: float = 0.75

    def __post_init__(self):
        label = {"period": "the control period", "v_max": "the speed limit v_max",
                 "a_max": "the acceleration limit a_max"}

        def finite_positive(name, values):
            vals = np.asarray(values, dtype=np.float64).ravel()
            if vals.size == 0 or not np.all(np.isfinite(vals)) or not np.all(vals > 0):
                raise ConfigError(name, f"{label.get(name, name)} must be finite and > 0, got {_show(values)}")

        finite_positive("period", self.period)
        finite_positive("stale_periods", self.stale_periods)
        finite_positive("servo_gain", self.servo_gain)
        finite_positive("servo_tol", self.servo_tol)
        finite_positive("max_step_fraction", self.max_step_fraction)
        for name, v in (("v_max", self.v_max), ("a_max", self.a_max)):
            if len(v) != 2:
                raise ConfigError(name, f"{label[name]} needs 2 values (ydot, zdot), got {_show(v)}")
            finite_positive(name, v)
        if self.period > MAX_PERIOD_S:
            raise ConfigError("period", f"control period {self.period:g} s is longer than {MAX_PERIOD_S:g} s "
                                        f"(control rate below {1 / MAX_PERIOD_S:g} Hz)")
        if self.stale_after > MAX_STALE_S:
            raise ConfigError("stale_periods", f"the watchdog limit {self.stale_periods:g} periods x {self.period:g} s = "
                                               f"{self.stale_after:g} s exceeds {MAX_STALE_S:g} s: the watchdog "
                                               "would not protect the arm")
        if len(self.box_low) != 3 or len(self.box_high) != 3 or not np.all(
                np.isfinite(np.asarray(self.box_low + self.box_high, dtype=np.float64))) or any(
            lo >= hi for lo, hi in zip(self.box_low, self.box_high)
        ):
            raise ConfigError("workspace", f"the workspace box needs 3 finite low < high pairs (y, z, alpha), got low "
                                           f"{_show(self.box_low)}, high {_show(self.box_high)}")

    @property
    def step_limit(self) -> np.ndarray:
        """m/s per axis: the most a command may change in one control step,
        ``min(a_max * period, max_step_fraction * v_max)``."""
        return np.minimum(np.asarray(self.a_max) * self.period,
                          self.max_step_fraction * np.asarray(self.v_max))

    def pose_problem(self, pose: Pose | None, now: float) -> str | None:
        """Why ``pose`` cannot be trusted at backend time ``now`` (None if it can):
        a non-finite clock, a missing pose, a non-finite time stamp, older than :attr:`stale_after`, or stamped
        more than :attr:`stale_after` in the future (a clock or driver fault)."""
        if not np.isfinite(now):
            return f"the backend clock gave {now}"
        if pose is None:
            return "no pose received"
        t = float(pose.t)
        if not np.isfinite(t):
            return f"pose time stamp {t} is not finite"
        if now - t > self.stale_after:
            return f"pose is {now - t:.3f} s old (limit {self.stale_after:.3f} s)"
        if t - now > self.stale_after:
            return f"pose is stamped {t - now:.3f} s in the future (limit {self.stale_after:.3f} s)"
        return None

    @property
    def stale_after(self) -> float:
        return self.stale_periods * self.period

    def inside(self, pose: Pose) -> bool:
        p = pose.as_array()
        return bool(np.all(p >= np.asarray(self.box_low)) and np.all(p <= np.asarray(self.box_high)))
