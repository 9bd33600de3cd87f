"""Safety layer, always on: wraps any backend.

:class:`SafeRobot` is itself a :class:`~.interface.RobotInterface`; the runner and
the learner only ever talk to it. What it guarantees:

- **Velocity clamp**: each command axis is clipped to ``|v| <= v_max``.
- **Acceleration clamp**: a command differs from the previous one by at most
  ``a_max * dt`` per axis (dt = time since the previous command, capped at one
  control period). Stopping is exempt: :meth:`stop` always sends zero at once.
- **Workspace box** on (y, z, alpha): a pose outside it stops the arm and raises
  :class:`~.interface.WorkspaceExit` (the skill graph's error condition: the
  runner then goes back to the pre-condition, through :meth:`recover_motion`,
  which moves with the box check relaxed to the recovery box).
- **Watchdog**: a pose older than ``stale_periods`` control periods (2 by
  default) or a dropped connection stops the arm and raises
  :class:`~.interface.StalePose` / :class:`~.interface.ConnectionLost`. Every
  command checks first; on a real-time backend a background thread also checks
  every half period, so the arm stops even if the main loop hangs (it also
  stops the arm when no new command came for ``stale_periods`` periods).
- **Stop on exit**: used as a context manager it stops the arm on any exception,
  including ``KeyboardInterrupt`` (Ctrl-C), and on normal exit.
- Everything (ticks, clamps, trips, exceptions) goes to the :class:`~.runlog.RunLog`.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np

from .interface import (
    ConnectionLost,
    Pose,
    RobotError,
    SafetyTripped,
    StalePose,
    WorkspaceExit,
    servo_to,
)
from .runlog import RunLog


@dataclass(frozen=True)
class SafetyConfig:
    period: float = 0.2  # control period (s); 5 Hz as on the paper's UR5
    v_max: tuple[float, float] = (0.03, 0.03)  # m/s per axis (ydot, zdot)
    a_max: tuple[float, float] = (0.3, 0.3)  # m/s^2 per axis
    # workspace box in the task frame, (y, z, alpha) low / high
    box_low: tuple[float, float, float] = (-0.06, -0.03, -0.8)
    box_high: tuple[float, float, float] = (0.06, 0.10, 0.8)
    stale_periods: float = 2.0
    servo_gain: float = 2.0
    servo_tol: float = 1e-3

    def __post_init__(self):
        if self.period <= 0:
            raise ValueError(f"control period must be > 0, got {self.period}")
        if self.stale_periods <= 0:
            raise ValueError(f"stale_periods must be > 0, got {self.stale_periods}")
        if min(self.v_max) <= 0 or min(self.a_max) <= 0:
            raise ValueError(f"v_max and a_max must be > 0, got {self.v_max}, {self.a_max}")
        if len(self.box_low) != 3 or len(self.box_high) != 3 or any(
            lo >= hi for lo, hi in zip(self.box_low, self.box_high)
        ):
            raise ValueError(f"workspace box needs 3 low < high pairs, got {self.box_low} / {self.box_high}")

    @property
    def stale_after(self) -> float:
        return self.stale_periods * self.period

    def inside(self, pose: Pose) -> bool:
        p = pose.as_array()
        return bool(np.all(p >= np.asarray(self.box_low)) and np.all(p <= np.asarray(self.box_high)))


@dataclass
class _State:
    last_cmd: np.ndarray = field(default_factory=lambda: np.zeros(2))
    last_cmd_t: float | None = None
    moving: bool = False
    tripped: str | None = None


class SafeRobot:
    """Wraps a backend with clamps, workspace box, watchdog and stop-on-exit."""

    def __init__(self, backend, config: SafetyConfig, log: RunLog, *, watchdog_thread: bool | None = None):
        self.backend = backend
        self.config = config
        self.log = log
        self.simulated = bool(backend.simulated)
        self._s = _State()
        self._lock = threading.RLock()
        self._thread_on = (not self.simulated) if watchdog_thread is None else watchdog_thread
        self._halt = threading.Event()
        self._thread: threading.Thread | None = None
        self._check_box = True

    # --- lifecycle -----------------------------------------------------------------
    def __enter__(self):
        if self._thread_on and self._thread is None:
            self._thread = threading.Thread(target=self._watchdog_loop, name="robot-watchdog", daemon=True)
            self._thread.start()
        self.log.event(self.now(), "start", backend=type(self.backend).__name__, safety=self.config.__dict__)
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            self.log.event(self._now_safe(), "exception", type=exc_type.__name__, message=str(exc))
        self._halt.set()
        if self._thread is not None:
            self._thread.join(timeout=2 * self.config.period + 1.0)
        try:
            self.stop(reason="exit" if exc_type is None else f"exit on {exc_type.__name__}")
        except Exception as e:
            self.log.event(self._now_safe(), "stop_failed", error=f"{type(e).__name__}: {e}")
            if exc_type is None:
                raise
            # keep the original error; the failed stop is in the log (and the message says why)
        finally:
            self.log.event(self._now_safe(), "end")
        return False  # never swallow

    # --- interface -----------------------------------------------------------------
    def now(self) -> float:
        return self.backend.now()

    @property
    def connected(self) -> bool:
        return self.backend.connected

    def sleep_until(self, t: float) -> None:
        self.backend.sleep_until(t)

    def close(self) -> None:
        self.stop(reason="close")
        self.backend.close()

    def set_wrist(self, soft: bool) -> None:
        self.check()
        self.log.event(self.now(), "wrist", soft=bool(soft))
        self.backend.set_wrist(soft)

    def latest_pose(self) -> Pose:
        """The latest pose, checked: fresh, connected, inside the workspace box."""
        with self._lock:
            if self._s.tripped is not None:
                cls = {"connection lost": ConnectionLost, "stale pose": StalePose}.get(self._s.tripped, SafetyTripped)
                raise cls(f"watchdog stopped the arm: {self._s.tripped}")
            if not self.backend.connected:
                self._trip("connection lost")
                raise ConnectionLost("connection to the arm dropped; arm stopped")
            pose = self.backend.latest_pose()
            now = self.now()
            if pose is None or now - pose.t > self.config.stale_after:
                age = None if pose is None else now - pose.t
                self._trip("stale pose", age=age)
                raise StalePose(
                    "no pose received" if pose is None else
                    f"pose is {age:.3f} s old (limit {self.config.stale_after:.3f} s); arm stopped")
            if self._check_box and not self.config.inside(pose):
                self.stop(reason="workspace exit", pose=pose.to_json())
                raise WorkspaceExit(f"pose {pose.as_array().round(4).tolist()} left the workspace box; arm stopped")
            return pose

    def check(self) -> Pose:
        return self.latest_pose()

    def send_velocity(self, ydot: float, zdot: float, **log_extra) -> np.ndarray:
        """Clamp and send; returns the command actually sent."""
        with self._lock:
            pose = self.latest_pose()
            raw = np.array([ydot, zdot], dtype=np.float64)
            if not np.all(np.isfinite(raw)):
                self.stop(reason="non-finite command", cmd_raw=raw.tolist())
                raise RobotError(f"non-finite velocity command {raw.tolist()}; arm stopped")
            now = self.now()
            v_max = np.asarray(self.config.v_max)
            cmd = np.clip(raw, -v_max, v_max)
            dt = self.config.period if self._s.last_cmd_t is None else min(now - self._s.last_cmd_t, self.config.period)
            dv = np.asarray(self.config.a_max) * max(dt, 0.0)
            cmd = np.clip(cmd, self._s.last_cmd - dv, self._s.last_cmd + dv)
            if not np.allclose(cmd, raw):
                self.log.event(now, "clamp", cmd_raw=raw.tolist(), cmd=cmd.tolist())
            self.backend.send_velocity(float(cmd[0]), float(cmd[1]))
            self._s.last_cmd, self._s.last_cmd_t = cmd, now
            self._s.moving = bool(np.any(cmd != 0.0))
            self.log.tick(now, pose, cmd, **log_extra)
            return cmd

    def stop(self, reason: str = "stop", **fields) -> None:
        with self._lock:
            self._s.last_cmd = np.zeros(2)
            self._s.last_cmd_t = self._now_safe()
            self._s.moving = False
            try:
                self.backend.stop()
            finally:
                self.log.event(self._now_safe(), "stop", reason=reason, **fields)

    def move_to(self, y: float, z: float, tol: float | None = None, timeout: float = 10.0) -> bool:
        """Pre-designed position control, by velocity servoing through the clamps."""
        tol = self.config.servo_tol if tol is None else tol
        self.log.event(self.now(), "move_to", target=[y, z], tol=tol)
        ok = servo_to(self, y, z, tol=tol, timeout=timeout, gain=self.config.servo_gain, period=self.config.period / 4)
        self.log.event(self.now(), "move_to_done", reached=ok)
        return ok

    def recover_motion(self):
        """Context in which the workspace box is not enforced (for the move back to the
        pre-condition after a workspace exit; velocity clamps and the watchdog stay on)."""
        robot = self

        class _Ctx:
            def __enter__(self_):
                robot._check_box = False

            def __exit__(self_, *exc):
                robot._check_box = True
                return False

        return _Ctx()

    # --- internals -----------------------------------------------------------------
    def _now_safe(self) -> float:
        try:
            return float(self.backend.now())
        except Exception:  # noqa: BLE001 - logging must not mask the real error
            return float("nan")

    def _trip(self, reason: str, **fields) -> None:
        self.stop(reason=reason, **fields)
        self.log.event(self._now_safe(), "watchdog", reason=reason, **fields)

    def _watchdog_loop(self) -> None:
        half = self.config.period / 2
        while not self._halt.wait(half):
            with self._lock:
                if not self._s.moving:
                    continue
                now = self._now_safe()
                reason = None
                if not self.backend.connected:
                    reason = "connection lost"
                else:
                    pose = self.backend.latest_pose()
                    if pose is None or now - pose.t > self.config.stale_after:
                        reason = "stale pose"
                    elif self._s.last_cmd_t is not None and now - self._s.last_cmd_t > self.config.stale_after:
                        reason = "no command refresh"
                if reason is not None:
                    self._s.tripped = reason
                    try:
                        self._trip(reason)
                    except Exception as e:  # noqa: BLE001 - keep watching; the main loop sees `tripped`
                        self.log.event(now, "watchdog_stop_failed", error=repr(e))
