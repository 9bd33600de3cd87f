"""A local rosbridge-protocol (v2 JSON) websocket server for tests, with an arm behind it.

Speaks the subset roslibpy uses: ``advertise`` / ``unadvertise`` / ``publish`` /
``subscribe`` / ``unsubscribe`` / ``call_service`` (answered with
``service_response``). Runs ``websockets`` on its own asyncio loop in a
background thread, bound to 127.0.0.1 on a free port.

The arm is :class:`softpeg_jax.robot.kinematic.KinematicArm` (fast, real time):
a publish on the command topic sets its velocity (twist mapped back to the task
frame), the SetBool wrist service switches its mode, and a loop at ``pose_hz``
advances it and publishes its pose as a mocap ``PoseStamped`` on the pose topic.

Controls for tests: ``pause_poses()`` (mocap freezes: watchdog),
``drop_connections()`` (abort every client socket: disconnect). Faults a real
set-up can show:

- ``first_pose_delay`` (s): a subscriber gets its first pose only that long
  after subscribing (a slow mocap start); with ``pose_hz=5`` a 5 Hz stream;
- ``inject(fault)``: every later pose message is ``"zero_quaternion"`` (an
  all-zero orientation), ``"no_pose"`` (the ``pose`` field missing) or
  ``"string_field"`` (``pose.position.x`` a string); ``inject(None)`` ends it;
- ``cmd_flip`` ("y" or "z"), or ``flip_axis(...)`` while running: the arm
  executes that task axis of every command with the opposite sign (a sign
  error in the command frame mapping);
- ``freeze()``: the bridge hangs with its socket open: nothing it receives is
  read or applied (kept in ``unread``), no pose goes out; the arm goes on with
  its last command; ``thaw()`` ends it (what came meanwhile stays unread);
- ``drop_frames(n)``: the next ``n`` pose frames are not sent (single dropped
  mocap frames);
- ``nan_coordinate(axis, frames)``: the mocap position coordinate ``axis``
  ("x", "y", "z") of the next ``frames`` pose messages (None: all) is NaN (a
  marker lost for a frame).

Everything the server received is in ``received`` (ops with a monotonic
receive time, and the connection number) for assertions.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import threading
import time

import numpy as np

from softpeg_jax.robot.kinematic import KinematicArm
from softpeg_jax.robot.rosbridge import RosbridgeConfig, parse_axis


class RosbridgeFixture:
    def __init__(self, cfg: RosbridgeConfig, arm: KinematicArm | None = None, pose_hz: float = 50.0,
                 first_pose_delay: float = 0.0, cmd_flip: str | None = None):
        self.cfg = cfg
        self.arm = arm or KinematicArm()
        self.pose_hz = pose_hz
        self.first_pose_delay = first_pose_delay
        self.flip = np.array([-1.0 if cmd_flip == "y" else 1.0, -1.0 if cmd_flip == "z" else 1.0])
        self.fault: str | None = None
        self.received: list[dict] = []
        self.unread: list[dict] = []  # what arrived while frozen
        self._frozen = False
        self._drop = 0
        self._nan: tuple[str, int | None] | None = None
        self.frames_sent = 0
        self._lock = threading.Lock()
        self._poses_on = threading.Event()
        self._poses_on.set()
        self._clients: dict[object, dict] = {}  # ws -> {"conn": n, "subs": set()}
        self._conn_ids = itertools.count(1)
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rosbridge-fixture", daemon=True)
        self.port: int | None = None

    # --- controls ----------------------------------------------------------------------
    def start(self) -> "RosbridgeFixture":
        self._thread.start()
        if not self._ready.wait(10):
            raise RuntimeError("rosbridge fixture did not start")
        return self

    def close(self) -> None:
        if self._loop.is_running():
            asyncio.run_coroutine_threadsafe(self._shutdown(), self._loop).result(5)
        self._thread.join(5)

    def pause_poses(self) -> None:
        self._poses_on.clear()

    def resume_poses(self) -> None:
        self._poses_on.set()

    def inject(self, fault: str | None) -> None:
        if fault not in (None, "zero_quaternion", "no_pose", "string_field"):
            raise ValueError(f"unknown fault {fault!r}")
        self.fault = fault

    def flip_axis(self, axis: str | None) -> None:
        self.flip = np.array([-1.0 if axis == "y" else 1.0, -1.0 if axis == "z" else 1.0])

    def freeze(self) -> None:
        self._frozen = True

    def thaw(self) -> None:
        self._frozen = False

    def drop_frames(self, n: int = 1) -> None:
        self._drop += int(n)

    def nan_coordinate(self, axis: str | None, frames: int | None = 1) -> None:
        if axis not in (None, "x", "y", "z"):
            raise ValueError(f"unknown mocap axis {axis!r}")
        self._nan = None if axis is None else (axis, frames)

    def drop_connections(self) -> None:
        def _abort():
            for ws in list(self._clients):
                ws.transport.abort()
        self._loop.call_soon_threadsafe(_abort)

    def ops(self, op: str, name: str | None = None) -> list[dict]:
        with self._lock:
            return [r for r in self.received if r["op"] == op and
                    (name is None or r.get("topic", r.get("service")) == name)]

    def twists(self) -> list[tuple[float, int, np.ndarray]]:
        """(receive time, connection, task-frame (ydot, zdot)) of every command received."""
        return [(r["t_rx"], r["conn"], self.task_velocity(r["msg"])) for r in self.ops("publish", self.cfg.cmd_topic)]

    def wait_for(self, predicate, timeout: float = 5.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if predicate():
                return True
            time.sleep(0.01)
        return bool(predicate())

    # --- frame mapping (the inverse of what the backend does) --------------------------
    def task_velocity(self, msg: dict) -> np.ndarray:
        lin = (msg["twist"] if "twist" in msg else msg)["linear"]
        v = np.array([lin["x"], lin["y"], lin["z"]])
        return np.array([v @ parse_axis(self.cfg.cmd_y_axis), v @ parse_axis(self.cfg.cmd_z_axis)])

    def pose_msg(self) -> dict:
        y, z = self.arm.tip()
        p = np.asarray(self.cfg.hole_position) + y * parse_axis(self.cfg.pose_y_axis) + z * parse_axis(self.cfg.pose_z_axis)
        a = self.arm.alpha + self.cfg.alpha_offset
        n = parse_axis(self.cfg.alpha_axis)
        qv = math.sin(a / 2) * n
        now = time.time()
        return {"header": {"frame_id": "world", "stamp": {"secs": int(now), "nsecs": int((now % 1) * 1e9)}},
                "pose": {"position": dict(zip("xyz", map(float, p))),
                         "orientation": {"x": float(qv[0]), "y": float(qv[1]), "z": float(qv[2]), "w": math.cos(a / 2)}}}

    def faulty(self, msg: dict) -> dict:
        """``msg`` with the injected fault (if any)."""
        if self.fault == "zero_quaternion":
            msg["pose"]["orientation"] = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 0.0}
        elif self.fault == "no_pose":
            del msg["pose"]
        elif self.fault == "string_field":
            msg["pose"]["position"]["x"] = "0.5"
        if self._nan is not None:
            axis, left = self._nan
            msg["pose"]["position"][axis] = float("nan")
            if left is not None:
                self._nan = (axis, left - 1) if left > 1 else None
        return msg

    # --- server ------------------------------------------------------------------------
    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._loop.run_until_complete(self._main())

    async def _main(self) -> None:
        from websockets.asyncio.server import serve

        self._stop = asyncio.Event()
        async with serve(self._handler, "127.0.0.1", 0) as server:
            self.port = server.sockets[0].getsockname()[1]
            pub = asyncio.ensure_future(self._pose_loop())
            self._ready.set()
            await self._stop.wait()
            pub.cancel()

    async def _shutdown(self) -> None:
        for ws in list(self._clients):
            ws.transport.abort()
        self._stop.set()

    def _record(self, ws, msg: dict) -> None:
        with self._lock:
            self.received.append({**msg, "t_rx": time.monotonic(), "conn": self._clients[ws]["conn"]})

    async def _handler(self, ws) -> None:
        self._clients[ws] = {"conn": next(self._conn_ids), "subs": set(), "since": {}}
        try:
            async for raw in ws:
                msg = json.loads(raw)
                if self._frozen:  # hung: the message is never read
                    with self._lock:
                        self.unread.append({**msg, "t_rx": time.monotonic()})
                    continue
                self._record(ws, msg)
                op = msg.get("op")
                if op == "subscribe":
                    self._clients[ws]["subs"].add(msg["topic"])
                    self._clients[ws]["since"].setdefault(msg["topic"], time.monotonic())
                elif op == "unsubscribe":
                    self._clients[ws]["subs"].discard(msg["topic"])
                elif op == "publish" and msg["topic"] == self.cfg.cmd_topic:
                    self.arm.cmd = self.flip * self.task_velocity(msg["msg"])
                elif op == "call_service":
                    await ws.send(json.dumps(self._service(msg)))
        except Exception:  # noqa: BLE001 - an aborted client ends its handler
            pass
        finally:
            self._clients.pop(ws, None)

    def _service(self, msg: dict) -> dict:
        name = msg["service"]
        if name == self.cfg.wrist_service:
            self.arm.soft = bool(msg.get("args", {}).get("data"))
            values, ok = {"success": True, "message": f"soft={self.arm.soft}"}, True
        elif name == self.cfg.stop_service:
            self.arm.cmd = np.zeros(2)
            values, ok = {"success": True, "message": "stopped"}, True
        else:
            values, ok = f"service {name} does not exist", False
        return {"op": "service_response", "id": msg.get("id"), "service": name, "values": values, "result": ok}

    async def _pose_loop(self) -> None:
        dt = 1.0 / self.pose_hz
        last = time.monotonic()
        while True:
            await asyncio.sleep(dt)
            now = time.monotonic()
            self.arm.advance(now - last)
            last = now
            if not self._poses_on.is_set() or self._frozen:
                continue
            if self._drop > 0:
                self._drop -= 1
                continue
            frame = json.dumps({"op": "publish", "topic": self.cfg.pose_topic, "msg": self.faulty(self.pose_msg())})
            self.frames_sent += 1
            for ws, info in list(self._clients.items()):
                since = info["since"].get(self.cfg.pose_topic, now)
                if self.cfg.pose_topic in info["subs"] and now - since >= self.first_pose_delay:
                    try:
                        await ws.send(frame)
                    except Exception:  # noqa: BLE001 - client went away
                        pass


def drive(robot, v, seconds, period=0.1):
    """Send the velocity ``v`` (ẏ, ż) through ``robot`` every ``period`` s for ``seconds`` s."""
    t = robot.now()
    end = t + seconds
    while robot.now() < end:
        robot.send_velocity(*v)
        t += period
        robot.sleep_until(t)
