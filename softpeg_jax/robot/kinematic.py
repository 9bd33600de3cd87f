"""A tiny numpy arm: first-order Cartesian velocity tracking plus a crude soft peg.

Not the paper's model (that is the MJX env behind :mod:`.sim`); it is a fast test
double: the arm behind the rosbridge test fixture, and a backend for unit tests
of the runner and the safety layer. The arm position (y_a, z_a) follows the
commanded velocity with a first-order lag ``tau``. The peg tip is the arm
position, except that it cannot go below the floor (surface at z = 0, a hole of
half-width ``hole_r`` and depth ``hole_depth`` at y = 0); in soft mode the
wrist lets the arm press below the tip, and sliding while pressed tilts the
peg (``alpha`` relaxes to ``-tilt_gain * ydot``); rigid mode or no contact lets
alpha relax to 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .interface import Pose, VelocityServoMixin


@dataclass
class KinematicArmConfig:
    tau: float = 0.05  # s, velocity tracking lag
    hole_r: float = 0.006
    hole_depth: float = 0.03
    tilt_gain: float = 10.0  # rad per (m/s)
    tilt_tau: float = 0.2
    substep: float = 0.01


class KinematicArm:
    def __init__(self, y: float = 0.03, z: float = 0.05, config: KinematicArmConfig | None = None):
        self.cfg = config or KinematicArmConfig()
        self.arm = np.array([y, z], dtype=np.float64)
        self.vel = np.zeros(2)
        self.cmd = np.zeros(2)
        self.alpha = 0.0
        self.soft = False
        self.t = 0.0

    def floor(self, y: float) -> float:
        return -self.cfg.hole_depth if abs(y) < self.cfg.hole_r else 0.0

    def tip(self) -> np.ndarray:
        y, z = self.arm
        return np.array([y, max(z, self.floor(y))])

    def pose(self) -> Pose:
        y, z = self.tip()
        return Pose(self.t, float(y), float(z), float(self.alpha))

    def advance(self, dt: float) -> None:
        c = self.cfg
        n = max(1, int(round(dt / c.substep)))
        h = dt / n
        for _ in range(n):
            self.vel += (self.cmd - self.vel) * min(1.0, h / c.tau)
            self.arm += self.vel * h
            y, z = self.arm
            fl = self.floor(y)
            if not self.soft and z < fl:  # rigid: the arm cannot push through the floor
                self.arm[1] = fl
                self.vel[1] = max(self.vel[1], 0.0)
            contact = self.soft and self.arm[1] < fl + 1e-4 and fl == 0.0
            a_target = -c.tilt_gain * self.vel[0] if contact else 0.0
            self.alpha += (a_target - self.alpha) * min(1.0, h / c.tilt_tau)
            self.t += h


class KinematicBackend(VelocityServoMixin):
    """:class:`KinematicArm` behind the robot interface, on a simulated clock."""

    simulated = True

    def __init__(self, arm: KinematicArm | None = None):
        self.arm = arm or KinematicArm()
        self.sent: list[tuple[float, float, float]] = []  # (t, ydot, zdot) as received
        self.wrist_calls: list[bool] = []
        self.stops = 0

    def now(self) -> float:
        return self.arm.t

    def latest_pose(self) -> Pose:
        return self.arm.pose()

    def send_velocity(self, ydot: float, zdot: float) -> None:
        self.arm.cmd = np.array([ydot, zdot], dtype=np.float64)
        self.sent.append((self.arm.t, float(ydot), float(zdot)))

    def set_wrist(self, soft: bool) -> None:
        self.arm.soft = bool(soft)
        self.wrist_calls.append(bool(soft))

    def stop(self) -> None:
        self.send_velocity(0.0, 0.0)
        self.stops += 1

    def sleep_until(self, t: float) -> None:
        if t > self.arm.t:
            self.arm.advance(t - self.arm.t)

    @property
    def connected(self) -> bool:
        return True

    def close(self) -> None:
        self.stop()
