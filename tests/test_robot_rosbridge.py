"""The rosbridge backend against a local rosbridge-protocol server (tests/rosbridge_fixture.py).

roslibpy connects for real (websocket on 127.0.0.1); behind the server is the
kinematic arm (softpeg_jax.robot.kinematic, real time, fast). Every stop is
verified on what the SERVER received: a zero twist (and the stop service call).
"""

from __future__ import annotations

import dataclasses
import socket
import time

import numpy as np
import pytest

from rosbridge_fixture import RosbridgeFixture
from softpeg_jax import cli
from softpeg_jax.robot import skills
from softpeg_jax.robot.interface import ConnectionFailed, ConnectionLost, RobotError, StalePose, WorkspaceExit
from softpeg_jax.robot.kinematic import KinematicArm
from softpeg_jax.robot.rosbridge import RosbridgeBackend, RosbridgeConfig, pose_from_msg
from softpeg_jax.robot.runlog import RunLog, read_log
from softpeg_jax.robot.safety import SafeRobot, SafetyConfig

# non-trivial frames: task y = world -y, z = world +z, alpha about world +x; hole away from the origin
BASE = RosbridgeConfig(
    host="127.0.0.1", port=1, connect_timeout=3.0, pose_topic="/mocap/gripper/pose",
    cmd_topic="/arm/twist_cmd", cmd_type="geometry_msgs/TwistStamped", wrist_service="/wrist/set_soft",
    stop_service="/arm/stop", pose_y_axis="-y", pose_z_axis="+z", alpha_axis="+x",
    hole_position=(0.5, 0.1, 0.2), cmd_y_axis="-y", cmd_z_axis="+z", reconnect_grace=5.0)
SAFE = SafetyConfig(period=0.1, v_max=(0.03, 0.03), a_max=(10.0, 10.0))


@pytest.fixture
def bridge():
    fx = RosbridgeFixture(BASE, KinematicArm(y=0.0, z=0.02)).start()
    cfg = dataclasses.replace(BASE, port=fx.port)
    backend = RosbridgeBackend(cfg)
    assert fx.wait_for(lambda: backend.latest_pose() is not None), "no pose arrived"
    yield fx, backend
    backend.close()
    fx.close()


def _drive(robot, v, seconds, period=0.1):
    t = robot.now()
    end = t + seconds
    while robot.now() < end:
        robot.send_velocity(*v)
        t += period
        robot.sleep_until(t)


def _zero_after(fx, t0, conn=None):
    return any(np.allclose(v, 0.0) and t >= t0 and (conn is None or c == conn) for t, c, v in fx.twists())


def test_pose_and_twist_mapping_and_wrist_service(bridge, tmp_path):
    fx, b = bridge
    p = b.latest_pose()
    y, z = fx.arm.tip()
    assert (p.y, p.z, p.alpha) == pytest.approx((y, z, fx.arm.alpha), abs=1e-4)
    # a tilted pose round-trips through the quaternion
    fx.arm.alpha = 0.2
    assert pose_from_msg(b.cfg, fx.pose_msg(), 0.0).alpha == pytest.approx(0.2)
    fx.arm.alpha = 0.0
    with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, SAFE, log) as r:
        r.set_wrist(True)
        assert fx.arm.soft
        r.send_velocity(0.01, -0.005)
        assert fx.wait_for(lambda: fx.twists() and np.allclose(fx.twists()[-1][2], [0.01, -0.005]))
        msg = fx.ops("publish", BASE.cmd_topic)[-1]["msg"]
        assert msg["header"]["frame_id"] == "base_link"
        assert msg["twist"]["linear"]["y"] == pytest.approx(-0.01)  # task y = world -y
        r.set_wrist(False)
        assert not fx.arm.soft
    calls = [c["args"]["data"] for c in fx.ops("call_service", BASE.wrist_service)]
    assert calls == [True, False]
    assert fx.ops("advertise", BASE.cmd_topic) and fx.ops("subscribe", BASE.pose_topic)


def test_too_large_command_is_clamped_on_the_wire(bridge, tmp_path):
    fx, b = bridge
    with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, SAFE, log) as r:
        r.send_velocity(1.0, -2.0)  # 1 m/s, 2 m/s requested
        assert fx.wait_for(lambda: len(fx.twists()) >= 1)
        time.sleep(0.05)
    received = [v for _, _, v in fx.twists()]
    np.testing.assert_allclose(received[0], [0.03, -0.03])
    assert max(np.abs(received).max(), 0) <= 0.03 + 1e-12
    np.testing.assert_allclose(received[-1], 0.0)  # stopped on exit


def test_watchdog_stops_when_the_mocap_stream_freezes(bridge, tmp_path):
    fx, b = bridge
    log = RunLog(tmp_path / "l.jsonl")
    with pytest.raises((StalePose, RobotError)):
        with SafeRobot(b, SAFE, log) as r:
            _drive(r, (0.005, 0.0), 0.3)
            t_pause = time.monotonic()
            fx.pause_poses()
            _drive(r, (0.005, 0.0), 2.0)  # must not get far
    log.close()
    assert fx.wait_for(lambda: _zero_after(fx, t_pause))
    moving_after = [t - t_pause for t, _, v in fx.twists() if t > t_pause and not np.allclose(v, 0.0)]
    # stale after 2 periods (0.2 s); allow scheduling slack
    assert not moving_after or max(moving_after) < 0.2 + 0.15
    assert any(e.get("event") == "watchdog" for e in read_log(tmp_path / "l.jsonl"))


def test_watchdog_thread_stops_a_hung_main_loop(bridge, tmp_path):
    fx, b = bridge
    with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, SAFE, log) as r:
        r.send_velocity(0.005, 0.0)
        t_pause = time.monotonic()
        fx.pause_poses()
        time.sleep(0.6)  # the main loop "hangs": no calls at all
        assert _zero_after(fx, t_pause), "the watchdog thread did not stop the arm"
        with pytest.raises(RobotError, match="watchdog"):
            r.send_velocity(0.005, 0.0)


def test_workspace_exit_stops_the_arm(bridge, tmp_path):
    fx, b = bridge
    box = dataclasses.replace(SAFE, box_low=(-0.05, -0.03, -0.8), box_high=(0.006, 0.1, 0.8))
    with pytest.raises(WorkspaceExit):
        with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, box, log) as r:
            _drive(r, (0.02, 0.0), 3.0)
    assert fx.arm.tip()[0] > 0.006
    assert fx.wait_for(lambda: np.allclose(fx.twists()[-1][2], 0.0))
    assert fx.ops("call_service", BASE.stop_service)


def test_disconnect_stops_the_arm_after_reconnecting(bridge, tmp_path):
    fx, b = bridge
    log = RunLog(tmp_path / "l.jsonl")
    with pytest.raises(ConnectionLost):
        with SafeRobot(b, SAFE, log) as r:
            _drive(r, (0.005, 0.0), 0.3)
            t_drop = time.monotonic()
            fx.drop_connections()
            _drive(r, (0.005, 0.0), 3.0)
    log.close()
    # roslibpy reconnects (connection 2); the stop reaches the server there
    assert fx.wait_for(lambda: _zero_after(fx, t_drop, conn=2), timeout=6.0)
    assert [c for c in fx.ops("call_service", BASE.stop_service) if c["conn"] == 2]
    assert not [v for t, c, v in fx.twists() if c == 2 and not np.allclose(v, 0.0)], \
        "a motion command was sent after the connection dropped"
    ev = [e for e in read_log(tmp_path / "l.jsonl") if e.get("event") == "watchdog"]
    assert ev and ev[0]["reason"] == "connection lost"


def test_approach_and_contact_over_ros(bridge, tmp_path):
    fx, b = bridge
    cfg = skills.SkillConfig(rate=10.0)
    # This test is about the skills over ROS, not the watchdog (tested above):
    # allow 1 s of pose silence so that a loaded CI machine's scheduling gaps
    # (the fake arm publishes from a thread of this process) do not trip it.
    safe = dataclasses.replace(SAFE, a_max=(0.5, 0.5), stale_periods=10.0)
    with RunLog(tmp_path / "l.jsonl") as log, SafeRobot(b, safe, log) as r:
        obs = skills.Observer()
        assert skills.approach(r, cfg, obs).status == "transition"
        res = skills.contact(r, cfg, obs)
        assert res.status == "transition"
    assert [c["args"]["data"] for c in fx.ops("call_service", BASE.wrist_service)] == [False, True]
    y, z = fx.arm.tip()
    assert y == pytest.approx(-0.010, abs=1e-3) and z == pytest.approx(0.0, abs=1e-4)
    assert fx.arm.arm[1] < -0.001  # the arm pressed below the tip (springs loaded)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_bridge_names_host_and_port(capsys, tmp_path):
    port = _free_port()
    with pytest.raises(ConnectionFailed, match=f"127.0.0.1:{port}"):
        RosbridgeBackend(dataclasses.replace(BASE, port=port, connect_timeout=1.0))
    rc = cli.main(["robot", "learn", "--primitive", "fit", "--backend", "rosbridge", "--host", "127.0.0.1",
                   "--port", str(port), "--connect-timeout", "1", "--out", str(tmp_path / "s")])
    assert rc == 2
    assert f"127.0.0.1:{port}" in capsys.readouterr().err
