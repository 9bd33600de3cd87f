"""The robot interface every backend implements, and the errors the adapter raises.

Coordinates are the paper's task frame, relative to the hole centre (Sec. V):
``y`` horizontal (m), ``z`` vertical (m, up), ``alpha`` peg tilt (rad). A command
is the desired Cartesian velocity of the arm ``(ydot_d, zdot_d)`` in m/s.

Time is the backend's clock (:meth:`RobotInterface.now`): wall-clock monotonic
seconds for the ROS backend, simulated seconds for the sim backend, log time for
replay. Code that loops at a fixed rate asks the backend to
:meth:`~RobotInterface.sleep_until` the next tick, so the same runner drives a
real arm in real time and the simulator as fast as it can step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


class RobotError(RuntimeError):
    """Base class of the adapter's errors (all stop the arm before they propagate)."""


class ConnectionFailed(RobotError):
    """The backend could not be reached at start-up (message names host:port)."""


class ConnectionLost(RobotError):
    """The connection dropped while running."""


class StalePose(RobotError):
    """The watchdog found no fresh pose (older than its limit)."""


class WorkspaceExit(RobotError):
    """The pose left the workspace box: the error condition of the skill graph."""


class SafetyTripped(RobotError):
    """The background watchdog stopped the arm; the next command refuses to run."""


@dataclass(frozen=True)
class Pose:
    """A gripper pose in the task frame with the time it was measured (backend clock)."""

    t: float
    y: float
    z: float
    alpha: float

    def as_array(self) -> np.ndarray:
        return np.array([self.y, self.z, self.alpha], dtype=np.float64)

    def to_json(self) -> list[float]:
        return [self.t, self.y, self.z, self.alpha]


@runtime_checkable
class RobotInterface(Protocol):
    """What the skill runner and the learner need from an arm."""

    #: True when time only advances through :meth:`sleep_until` (simulation,
    #: replay); False for a real arm (the background watchdog then runs).
    simulated: bool

    def now(self) -> float:
        """Current time on the backend clock (s)."""

    def latest_pose(self) -> Pose | None:
        """Most recent gripper pose with its timestamp, or None if none arrived yet."""

    def send_velocity(self, ydot: float, zdot: float) -> None:
        """Command a Cartesian velocity (m/s); held until the next command."""

    def move_to(self, y: float, z: float, tol: float = 1e-3, timeout: float = 10.0) -> bool:
        """Move the gripper to (y, z) (pre-designed position control); True if reached."""

    def set_wrist(self, soft: bool) -> None:
        """Switch the compliant wrist: soft (True) or rigid (False)."""

    def stop(self) -> None:
        """Stop the arm now (zero velocity). Must be safe to call at any time, repeatedly."""

    def sleep_until(self, t: float) -> None:
        """Let time pass until ``now() >= t`` while the last command is applied."""

    @property
    def connected(self) -> bool:
        """False once the link to the arm is gone."""

    def close(self) -> None:
        """Release the backend (stops the arm first)."""


class VelocityServoMixin:
    """``move_to`` by closed-loop velocity control on the measured pose.

    Used when no native position controller is available over the link. The
    loop runs at ``servo_period`` and commands ``gain * error`` (m/s) per axis;
    speed limits come from whoever wraps the backend (:class:`SafeRobot`
    applies its clamps because it calls its own ``send_velocity``).
    """

    servo_gain: float = 2.0
    servo_period: float = 0.05

    def move_to(self, y: float, z: float, tol: float = 1e-3, timeout: float = 10.0) -> bool:
        return servo_to(self, y, z, tol=tol, timeout=timeout, gain=self.servo_gain, period=self.servo_period)


def servo_to(robot, y: float, z: float, *, tol: float, timeout: float, gain: float, period: float) -> bool:
    """P-control ``robot`` to (y, z) using only latest_pose/send_velocity/sleep_until."""
    t0 = robot.now()
    tick = t0
    while True:
        pose = robot.latest_pose()
        if pose is None:
            raise StalePose("no pose received while moving")
        ey, ez = y - pose.y, z - pose.z
        if math.hypot(ey, ez) <= tol:
            robot.stop()
            return True
        if robot.now() - t0 >= timeout:
            robot.stop()
            return False
        robot.send_velocity(gain * ey, gain * ez)
        tick += period
        robot.sleep_until(tick)
