"""ROS backend over rosbridge (roslibpy): mocap pose in, Cartesian twist out, wrist service.

Robot side (see docs/robot.md): ``rosbridge_server`` (websocket, port 9090), a
Cartesian velocity controller listening on a ``geometry_msgs/Twist`` or
``TwistStamped`` topic (MoveIt Servo, a twist controller), the motion-capture
node publishing the gripper's ``geometry_msgs/PoseStamped`` (mocap_optitrack,
vrpn_client_ros), and a ``std_srvs/SetBool`` service for the wrist
(``data: true`` = soft). Optionally a stop service (``std_srvs/Trigger``) called
on every stop, in addition to the zero twist.

Frames: the pose arrives in the mocap frame and the twist is sent in the
controller's frame; each has a signed-axis mapping to the task frame of the
paper (``y`` along the sliding direction, ``z`` up, ``alpha`` the rotation about
the axis normal to the y-z plane) and the hole centre is given in the mocap
frame. ``alpha`` is the twist angle of the orientation about that axis,
``2 atan2(q_vec . n, q_w)``, minus ``alpha_offset``.

Staleness is judged on the time the pose was *received* (host monotonic clock),
not the header stamp, so a mocap host with an offset clock cannot hide a frozen
stream; the header stamp is kept in the pose log.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from .interface import ConfigError, ConnectionFailed, ConnectionLost, Pose, RobotError, VelocityServoMixin

_AXES = {"x": 0, "y": 1, "z": 2}


def parse_axis(text: str) -> np.ndarray:
    """'+x', '-y', 'z' -> signed unit vector."""
    s = text.strip().lower()
    sign = -1.0 if s.startswith("-") else 1.0
    name = s.lstrip("+-")
    if name not in _AXES or len(s) - len(name) > 1:
        raise ValueError(f"axis must be one of x, y, z with an optional sign (e.g. '-y'), got {text!r}")
    v = np.zeros(3)
    v[_AXES[name]] = sign
    return v


@dataclass(frozen=True)
class RosbridgeConfig:
    host: str = "localhost"
    port: int = 9090
    connect_timeout: float = 5.0
    pose_topic: str = "/mocap_node/gripper/pose"
    pose_type: str = "geometry_msgs/PoseStamped"
    cmd_topic: str = "/servo_server/delta_twist_cmds"
    cmd_type: str = "geometry_msgs/TwistStamped"  # or geometry_msgs/Twist
    cmd_frame: str = "base_link"
    wrist_service: str = "/compliant_wrist/set_soft"
    wrist_service_type: str = "std_srvs/SetBool"
    stop_service: str | None = None  # e.g. a std_srvs/Trigger halting the controller
    stop_service_type: str = "std_srvs/Trigger"
    service_timeout: float = 3.0
    reconnect_grace: float = 3.0  # after a drop, how long stop() waits to deliver the zero twist
    # task frame <- mocap frame
    pose_y_axis: str = "+x"
    pose_z_axis: str = "+z"
    alpha_axis: str = "+y"
    hole_position: tuple[float, float, float] = (0.0, 0.0, 0.0)  # hole centre in the mocap frame (m)
    alpha_offset: float = 0.0
    # command frame <- task frame
    cmd_y_axis: str = "+x"
    cmd_z_axis: str = "+z"
    ros_version: int = 1  # header stamp layout: 1 {secs, nsecs}, 2 {sec, nanosec}

    def __post_init__(self):
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 1 <= self.port <= 65535:
            raise ConfigError("port", f"port must be an integer in 1..65535, got {self.port!r}")
        if not self.host:
            raise ConfigError("host", "host must not be empty")
        for name in ("connect_timeout", "service_timeout", "reconnect_grace"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(name, f"{name} must be a finite number of seconds > 0, got {v!r}")
        if len(self.hole_position) != 3 or not all(math.isfinite(float(v)) for v in self.hole_position):
            raise ConfigError("hole_position", f"hole_position needs 3 finite numbers (m), got {self.hole_position}")
        if not math.isfinite(float(self.alpha_offset)):
            raise ConfigError("alpha_offset", f"alpha_offset must be finite (rad), got {self.alpha_offset}")
        for a in (self.pose_y_axis, self.pose_z_axis, self.alpha_axis, self.cmd_y_axis, self.cmd_z_axis):
            parse_axis(a)
        if abs(parse_axis(self.pose_y_axis) @ parse_axis(self.pose_z_axis)) > 0:
            raise ConfigError("pose_axes", f"task y ({self.pose_y_axis}) and z ({self.pose_z_axis}) must be "
                                           "different mocap axes")
        if abs(parse_axis(self.cmd_y_axis) @ parse_axis(self.cmd_z_axis)) > 0:
            raise ConfigError("cmd_axes", f"task y ({self.cmd_y_axis}) and z ({self.cmd_z_axis}) must be "
                                          "different command axes")
        n = parse_axis(self.alpha_axis)
        if abs(n @ parse_axis(self.pose_y_axis)) > 0 or abs(n @ parse_axis(self.pose_z_axis)) > 0:
            raise ConfigError("pose_axes", f"the alpha axis ({self.alpha_axis}) must be the mocap axis normal to "
                                           f"the task y ({self.pose_y_axis}) and z ({self.pose_z_axis}) axes")
        if self.cmd_type.split("/")[-1] not in ("Twist", "TwistStamped"):
            raise ConfigError("cmd_type", f"cmd_type must be a Twist or TwistStamped type, got {self.cmd_type!r}")
        if self.ros_version not in (1, 2):
            raise ConfigError("ros_version", f"ros_version must be 1 or 2, got {self.ros_version}")

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"


class MalformedPose(ValueError):
    """A pose message that is not a valid ``geometry_msgs/PoseStamped``."""


def _numbers(msg, path: tuple[str, ...], keys: str) -> list[float]:
    node = msg
    for i, k in enumerate(path):
        if not isinstance(node, dict) or k not in node:
            where = ".".join(path[:i]) or "the message"
            raise MalformedPose(f"no '{k}' in {where}")
        node = node[k]
    out = []
    for k in keys:
        if not isinstance(node, dict) or k not in node:
            raise MalformedPose(f"no '{'.'.join(path + (k,))}'")
        v = node[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise MalformedPose(f"'{'.'.join(path + (k,))}' is {v!r}, not a number")
        out.append(float(v))
    return out


def pose_from_msg(cfg: RosbridgeConfig, msg: dict, t: float) -> Pose:
    """geometry_msgs/PoseStamped (as rosbridge JSON) -> task-frame Pose stamped ``t`` (s).

    A NaN position or orientation passes through as NaN (a mocap that lost
    tracking; the safety layer stops on it).

    Raises:
      MalformedPose: a missing field, a value that is not a number, or an
        all-zero orientation quaternion.
    """
    px, py, pz = _numbers(msg, ("pose", "position"), "xyz")
    qx, qy, qz, qw = _numbers(msg, ("pose", "orientation"), "xyzw")
    if qx == qy == qz == qw == 0.0:
        raise MalformedPose("the orientation quaternion is all zeros")
    rel = np.array([px, py, pz], dtype=np.float64) - np.asarray(cfg.hole_position)
    qv = np.array([qx, qy, qz], dtype=np.float64)
    alpha = 2.0 * math.atan2(_component(qv, cfg.alpha_axis), qw) - cfg.alpha_offset
    alpha = (alpha + math.pi) % (2 * math.pi) - math.pi
    return Pose(t, _component(rel, cfg.pose_y_axis), _component(rel, cfg.pose_z_axis), alpha)


def _component(v: np.ndarray, axis: str) -> float:
    """The signed component of ``v`` along a signed axis ('-y'): one coordinate, so that a
    NaN in another coordinate (a dot product would spread it) stays where it is."""
    u = parse_axis(axis)
    i = int(np.flatnonzero(u)[0])
    return float(u[i] * v[i])


def twist_msg(cfg: RosbridgeConfig, ydot: float, zdot: float) -> dict:
    v = ydot * parse_axis(cfg.cmd_y_axis) + zdot * parse_axis(cfg.cmd_z_axis)
    twist = {"linear": {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])},
             "angular": {"x": 0.0, "y": 0.0, "z": 0.0}}
    if cfg.cmd_type.split("/")[-1] == "Twist":
        return twist
    now = time.time()
    sec, frac = int(now), now - int(now)
    stamp = {"secs": sec, "nsecs": int(frac * 1e9)} if cfg.ros_version == 1 else {"sec": sec, "nanosec": int(frac * 1e9)}
    return {"header": {"frame_id": cfg.cmd_frame, "stamp": stamp}, "twist": twist}


@dataclass
class _Latest:
    pose: Pose | None = None
    header_stamp: dict | None = None
    count: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)


class RosbridgeBackend(VelocityServoMixin):
    """Real-time backend: poses from a mocap topic, twists to a controller, wrist by service."""

    simulated = False

    def __init__(self, config: RosbridgeConfig):
        import roslibpy  # heavy (twisted); imported only when this backend is used

        self.cfg = config
        self._roslibpy = roslibpy
        self._latest = _Latest()
        self._fault: str | None = None
        self._bad_count = 0
        self._unreachable = False  # a stop already waited reconnect_grace in vain
        self._lost = threading.Event()
        self.ros = roslibpy.Ros(host=config.host, port=config.port)
        try:
            self.ros.run(timeout=config.connect_timeout)
        except Exception as e:  # RosTimeoutError, or a transport error
            self._give_up()
            raise ConnectionFailed(
                f"could not connect to rosbridge at {config.host}:{config.port} "
                f"({config.url}) within {config.connect_timeout:g} s: {type(e).__name__}: {e}. "
                "Is rosbridge_server running there and reachable?") from None
        self._gen = 0  # connections made so far after the first
        self._gen_at_loss = 0
        self.ros.on("close", self._on_close)
        self.ros.on("ready", self._on_ready)
        self._pose_topic = roslibpy.Topic(self.ros, config.pose_topic, config.pose_type)
        self._pose_topic.subscribe(self._on_pose)
        self._cmd_topic = roslibpy.Topic(self.ros, config.cmd_topic, config.cmd_type)
        self._cmd_topic.advertise()
        self._wrist = roslibpy.Service(self.ros, config.wrist_service, config.wrist_service_type)
        self._stop_srv = (roslibpy.Service(self.ros, config.stop_service, config.stop_service_type)
                          if config.stop_service else None)

    def _give_up(self) -> None:
        factory = self.ros.factory
        if hasattr(factory, "stopTrying"):  # twisted ReconnectingClientFactory: no retries in the background
            from twisted.internet import reactor

            reactor.callFromThread(factory.stopTrying)
        if hasattr(factory, "maxRetries"):
            factory.maxRetries = 0

    def _on_close(self, *_):
        if not self._lost.is_set():
            self._gen_at_loss = self._gen
        self._lost.set()

    def _on_ready(self, proto) -> None:
        """Reconnected (reactor thread): the run is over, but make sure the arm gets a
        zero twist (and the stop service) right away on the new connection."""
        self._gen += 1
        if self._lost.is_set():
            # a new connection knows no publisher yet (roslibpy re-advertises only a second
            # later): advertise the command topic before the zero twist, or a bridge may drop it
            proto.send_ros_message(self._roslibpy.Message(
                {"op": "advertise", "id": f"advertise:{self.cfg.cmd_topic}:reconnect{self._gen}",
                 "type": self.cfg.cmd_type, "topic": self.cfg.cmd_topic, "latch": False, "queue_size": 100}))
            proto.send_ros_message(self._roslibpy.Message(
                {"op": "publish", "topic": self.cfg.cmd_topic, "msg": twist_msg(self.cfg, 0.0, 0.0)}))
            if self._stop_srv is not None:
                self._stop_srv.call(self._roslibpy.ServiceRequest({}), callback=lambda _r: None,
                                    errback=lambda _e: None)

    def _on_pose(self, msg: dict) -> None:
        """Reactor thread: parse; a malformed message latches :meth:`pose_fault` (never raises)."""
        try:
            pose = pose_from_msg(self.cfg, msg, time.monotonic())
        except Exception as e:  # noqa: BLE001 - MalformedPose, or anything odd: no traceback per message
            with self._latest.lock:
                self._bad_count += 1
                if self._fault is None:
                    self._fault = f"malformed pose message on {self.cfg.pose_topic}: {e}"
            return
        header = msg.get("header") if isinstance(msg, dict) else None
        with self._latest.lock:
            self._latest.pose = pose
            self._latest.header_stamp = header.get("stamp") if isinstance(header, dict) else None
            self._latest.count += 1

    @property
    def pose_source(self) -> str:
        """The pose stream, for messages: topic and bridge address."""
        return f"{self.cfg.pose_topic} at {self.cfg.host}:{self.cfg.port}"

    def describe_coordinate(self, name: str) -> str | None:
        """Where task coordinate ``name`` ('y', 'z', 'alpha') comes from, e.g. ``mocap -x``."""
        axis = {"y": self.cfg.pose_y_axis, "z": self.cfg.pose_z_axis}.get(name)
        if axis is not None:
            return f"mocap {axis}"
        return f"rotation about mocap {self.cfg.alpha_axis}" if name == "alpha" else None

    def pose_fault(self) -> str | None:
        """The first malformed pose message's problem (with the count so far), or None."""
        with self._latest.lock:
            if self._fault is None:
                return None
            return self._fault + (f" ({self._bad_count} malformed messages)" if self._bad_count > 1 else "")

    # --- interface -----------------------------------------------------------------
    def now(self) -> float:
        return time.monotonic()

    def latest_pose(self) -> Pose | None:
        with self._latest.lock:
            return self._latest.pose

    @property
    def connected(self) -> bool:
        return bool(self.ros.is_connected) and not self._lost.is_set()

    def send_velocity(self, ydot: float, zdot: float) -> None:
        if not self.connected:
            raise ConnectionLost(f"rosbridge connection to {self.cfg.host}:{self.cfg.port} lost")
        self._cmd_topic.publish(self._roslibpy.Message(twist_msg(self.cfg, ydot, zdot)))

    def set_wrist(self, soft: bool) -> None:
        if not self.connected:
            raise ConnectionLost(f"rosbridge connection to {self.cfg.host}:{self.cfg.port} lost")
        try:
            resp = self._wrist.call(self._roslibpy.ServiceRequest({"data": bool(soft)}),
                                    timeout=self.cfg.service_timeout)
        except Exception as e:
            raise RobotError(f"wrist service {self.cfg.wrist_service} failed: {type(e).__name__}: {e}") from None
        if not resp.get("success", False):
            raise RobotError(f"wrist service {self.cfg.wrist_service} refused "
                             f"{'soft' if soft else 'rigid'} mode: {resp.get('message', '')!r}")

    def stop(self) -> None:
        """Zero twist (and the stop service, if configured). After a drop, roslibpy
        reconnects by itself; the first stop after it waits up to ``reconnect_grace``
        s for it so the zero twist reaches the controller (later stops do not wait
        again).

        Raises:
          ConnectionLost: the zero twist was NOT delivered (the controller's own
            command timeout must then stop the arm; docs/robot.md).
          RobotError: the stop service failed.
        """
        if self._lost.is_set() or not self.ros.is_connected:
            # wait for roslibpy's reconnection (a new connection, not the dead one), once
            deadline = time.monotonic() + (0.0 if self._unreachable else self.cfg.reconnect_grace)
            while not self._reconnected() and time.monotonic() < deadline:
                time.sleep(0.02)
            if not self._reconnected():
                self._unreachable = True
                raise ConnectionLost(f"rosbridge at {self.cfg.host}:{self.cfg.port} unreachable")
        self._cmd_topic.publish(self._roslibpy.Message(twist_msg(self.cfg, 0.0, 0.0)))
        if self._stop_srv is not None:
            try:
                self._stop_srv.call(self._roslibpy.ServiceRequest({}), timeout=self.cfg.service_timeout)
            except Exception as e:
                raise RobotError(f"stop service {self.cfg.stop_service} failed: {type(e).__name__}: {e}") from None

    def _reconnected(self) -> bool:
        return bool(self.ros.is_connected) and (not self._lost.is_set() or self._gen > self._gen_at_loss)

    def sleep_until(self, t: float) -> None:
        dt = t - time.monotonic()
        if dt > 0:
            time.sleep(dt)

    def close(self) -> None:
        try:
            if self.ros.is_connected:
                self.stop()
                self._pose_topic.unsubscribe()
                self._cmd_topic.unadvertise()
                time.sleep(0.05)  # let the reactor flush the last messages
        finally:
            self._give_up()
            if self.ros.is_connected:
                self.ros.close()
