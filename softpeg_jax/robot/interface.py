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


class MoveDiverged(RobotError):
    """A pre-designed move did not approach its goal (moving away, or stalled);
    the arm was stopped. Usually a sign error in a frame mapping (``--cmd-axes``)."""


class CheckFailed(RobotError):
    """A bring-up check (``softpeg robot check``) measured something that makes running
    unsafe (a command axis that moves the arm the wrong way, no surface, a slow pose
    stream); the arm was stopped."""


class AxisMismatch(CheckFailed):
    """A command axis did not move the measured pose the same way (a sign error or a
    swapped axis in ``--cmd-axes`` / ``--pose-axes``); the arm was stopped."""


class ConfigError(ValueError):
    """A setting that voids a guarantee. ``field`` names the setting (e.g. ``v_max``),
    so that a front end can name its own flag for it."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field


class BadPose(RobotError):
    """The pose stream delivered a message that is not a valid pose (missing
    fields, a non-number, an all-zero quaternion); the arm was stopped."""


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


class ProgressMonitor:
    """Progress of a pre-designed move toward its goal, one distance per control tick.

    Args:
      what: the move, for the error message (e.g. ``"move_to (0.01, 0.004)"``).
      slack: m; a distance more than this above the best one so far counts as
        moving away (above the pose noise).
      diverge_ticks: consecutive ticks moving away after which the move diverged.
      stall_time: s; the move stalled if the best distance did not shrink by
        ``stall_progress`` m within this time.
      stall_progress: m (see ``stall_time``).

    :meth:`update` raises :class:`MoveDiverged` (the caller stops the arm first
    through :meth:`check`).
    """

    def __init__(self, what: str, *, slack: float = 1e-3, diverge_ticks: int = 3, stall_time: float = 1.0,
                 stall_progress: float = 2e-4):
        self.what, self.slack, self.diverge_ticks = what, slack, diverge_ticks
        self.stall_time, self.stall_progress = stall_time, stall_progress
        self.best = math.inf
        self.start: float | None = None
        self.away = 0
        self.mark_d, self.mark_t = math.inf, None

    def problem(self, d: float, t: float) -> str | None:
        """Record distance ``d`` (m) at time ``t`` (s); why the move failed, or None."""
        if self.start is None:
            self.start, self.mark_d, self.mark_t = d, d, t
        if d < self.best:
            self.best = d
        if d > self.best + self.slack:
            self.away += 1
            if self.away >= self.diverge_ticks:
                return (f"{self.what}: moving away from the goal (distance {1e3 * d:.1f} mm, "
                        f"closest {1e3 * self.best:.1f} mm, start {1e3 * self.start:.1f} mm, "
                        f"{self.away} control ticks in a row); check the sign of the command axes (--cmd-axes)")
        else:
            self.away = 0
        if self.mark_d - self.best >= self.stall_progress:
            self.mark_d, self.mark_t = self.best, t
        elif t - self.mark_t > self.stall_time:
            return (f"{self.what}: no progress toward the goal for {t - self.mark_t:.2f} s "
                    f"(distance {1e3 * d:.1f} mm, start {1e3 * self.start:.1f} mm); blocked, or a frame mapping "
                    "(--cmd-axes / --pose-axes) is wrong")
        return None

    def check(self, robot, d: float, t: float) -> None:
        """:meth:`problem`; on a failure stop ``robot`` and raise :class:`MoveDiverged`."""
        why = self.problem(d, t)
        if why is not None:
            try:
                robot.stop(reason="move diverged", detail=why)
            except TypeError:  # a bare backend's stop() takes no reason
                robot.stop()
            raise MoveDiverged(f"{why}; arm stopped")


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


def servo_to(robot, y: float, z: float, *, tol: float, timeout: float, gain: float, period: float,
             monitor: ProgressMonitor | None = None, axes: str = "yz") -> bool:
    """P-control ``robot`` to (y, z) using only latest_pose/send_velocity/sleep_until.

    Args:
      robot: a :class:`RobotInterface` (usually the :class:`SafeRobot`).
      y, z: goal in the task frame (m).
      tol: m; reached when the distance is at most this.
      timeout: s of backend time before giving up (the arm is stopped).
      gain: 1/s; command = gain * error (m/s).
      period: s between commands.
      monitor: progress check (default :class:`ProgressMonitor` with its defaults).
      axes: ``"yz"`` (to the point) or ``"z"`` (to the height ``z`` alone: y is
        neither commanded nor part of the distance, so a sideways swing of the
        measured tip, e.g. the compliant wrist springing back as the peg leaves
        the hole, is not taken for divergence).

    Returns:
      True if the goal was reached, False on the time-out.

    Raises:
      MoveDiverged: the distance grew for ``monitor.diverge_ticks`` ticks, or
        stalled (arm stopped).
      StalePose: no pose at all.
    """
    if axes not in ("yz", "z"):
        raise ValueError(f"axes must be 'yz' or 'z', got {axes!r}")
    monitor = monitor or ProgressMonitor(f"move to ({y:.4f}, {z:.4f})")
    t0 = robot.now()
    tick = t0
    while True:
        pose = robot.latest_pose()
        if pose is None:
            raise StalePose("no pose received while moving")
        ey = y - pose.y if axes == "yz" else 0.0
        ez = z - pose.z
        d = math.hypot(ey, ez)
        if d <= tol:
            robot.stop()
            return True
        now = robot.now()
        if now - t0 >= timeout:
            robot.stop()
            return False
        monitor.check(robot, d, now)
        robot.send_velocity(gain * ey, gain * ez)
        tick += period
        robot.sleep_until(tick)
