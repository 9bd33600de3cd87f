"""Guided bring-up (``softpeg robot check``): pose stream, command axes, surface height,
and the calibration file that ``robot run`` / ``robot learn`` take (``--calibration``).

Every step says what it will do and what it measured (``out``, stdout by default),
and moves the arm only through the :class:`~.safety.SafeRobot` (clamps, workspace
box, watchdog; a Ctrl-C stops the arm like any other exception):

1. **pose stream** (arm still): the rate of distinct pose frames and the longest
   gap, against the control rate and the watchdog's stale limit.
2. **command axes** (rigid wrist, a crawl): each task axis is commanded
   ``+travel`` at ``crawl_speed`` and the measured pose must move the same way
   (and not along the other axis); the first ``wrong_way`` metres against the
   command (or ``cross_tol`` sideways) stop the arm and refuse
   (:class:`~.interface.AxisMismatch`), within a fraction of a second and a
   millimetre. The axis then crawls back (checked the same way). The time from
   the first command to the first measured motion is the response latency.
3. **surface height** (soft wrist): a slow guarded descent beside the hole until
   the tip stops while the arm still descends (contact), at most ``max_descent``;
   then back up. The surface's height in the current task frame is the error of
   the hole height (``--hole``): the pre-condition of fit needs it within 0.5 mm.

:func:`calibration` turns the measurements into the file's contents (the hole
corrected by the measured surface height, the verified axis maps);
:func:`write_calibration` writes it atomically; :func:`read_calibration` checks
one. The same :func:`crawl` is what the skill runner uses to check a command axis
before a recovery after a learned primitive drove the wrong way.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import asdict, dataclass

import numpy as np

from .interface import AxisMismatch, CheckFailed

CALIBRATION_KIND = "softpeg robot calibration"
CALIBRATION_VERSION = 1
AXES = ("y", "z")


@dataclass(frozen=True)
class CheckConfig:
    """Speeds, distances and bounds of the bring-up checks (SI units)."""

    crawl_speed: float = 0.005  # m/s along the axis under test
    travel: float = 0.003  # m each axis is moved (and back)
    wrong_way: float = 0.0005  # m against the command: refused
    cross_tol: float = 0.0015  # m along the other task axis (more than along this one): refused
    motion_tol: float = 0.0002  # m: the first measured motion (response latency)
    axis_timeout: float = 3.0  # s for ``travel``
    descent_speed: float = 0.002  # m/s, the guarded descent
    max_descent: float = 0.03  # m below the start: no surface there is an error
    still_ratio: float = 0.25  # contact: the tip moved less than this share of the commanded descent
    stream_time: float = 1.0  # s of pose stream measured
    min_rate_ratio: float = 0.9  # the stream must run at least this share of the control rate

    def __post_init__(self):
        for k, v in asdict(self).items():
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{k} must be finite and > 0, got {v}")


def _say(out, msg: str) -> None:
    print(msg, file=out if out is not None else sys.stdout, flush=True)


def _tick(robot) -> float:
    return robot.config.period / 4


def crawl(robot, axis: str, sign: float, cfg: CheckConfig = CheckConfig(), *, travel: float | None = None) -> dict:
    """Command task ``axis`` ('y' or 'z') at ``sign * cfg.crawl_speed`` until the pose moved
    ``travel`` m that way; stop. The wrist mode is the caller's.

    Returns:
      ``{"axis", "sign", "moved" (m, signed along the command), "sideways" (m), "time" (s),
      "latency" (s from the first command to the first measured motion, or None)}``.

    Raises:
      AxisMismatch: the pose moved ``cfg.wrong_way`` against the command, or more along the
        other axis than along this one (past ``cfg.cross_tol``), or not at all (arm stopped).
    """
    i = AXES.index(axis)
    other = AXES[1 - i]
    travel = cfg.travel if travel is None else travel
    p0 = robot.latest_pose()
    start = np.array([p0.y, p0.z])
    t0 = tick = robot.now()
    latency = None
    v = [0.0, 0.0]
    v[i] = sign * cfg.crawl_speed
    word = "+" if sign > 0 else "-"
    while True:
        p = robot.latest_pose()
        now = robot.now()
        d = np.array([p.y, p.z]) - start
        along, side = sign * d[i], d[1 - i]
        if latency is None and (abs(along) >= cfg.motion_tol or abs(side) >= cfg.motion_tol):
            latency = now - t0
        if along <= -cfg.wrong_way:
            robot.stop(reason="axis check: wrong way", axis=axis, moved=float(along))
            raise AxisMismatch(
                f"commanded task {axis} {word}{1e3 * cfg.crawl_speed:g} mm/s, the measured {axis} moved "
                f"{1e3 * -along:.1f} mm the other way in {now - t0:.2f} s: the sign of {axis} in --cmd-axes "
                f"(or in --pose-axes) is wrong; arm stopped")
        if abs(side) >= cfg.cross_tol and abs(side) > abs(along):
            robot.stop(reason="axis check: sideways", axis=axis, sideways=float(side))
            raise AxisMismatch(
                f"commanded task {axis} {word}{1e3 * cfg.crawl_speed:g} mm/s, the measured pose moved "
                f"{1e3 * abs(side):.1f} mm along {other} (and {1e3 * along:.1f} mm along {axis}) in "
                f"{now - t0:.2f} s: --cmd-axes (or --pose-axes) maps {axis} to the wrong axis; arm stopped")
        if along >= travel:
            robot.stop(reason="axis check: done", axis=axis)
            return {"axis": axis, "sign": float(sign), "moved": float(along), "sideways": float(side),
                    "time": float(now - t0), "latency": latency}
        if now - t0 > cfg.axis_timeout:
            robot.stop(reason="axis check: timeout", axis=axis)
            raise AxisMismatch(
                f"commanded task {axis} {word}{1e3 * cfg.crawl_speed:g} mm/s for {cfg.axis_timeout:g} s, the "
                f"measured {axis} moved {1e3 * along:.2f} mm (wanted {1e3 * travel:g} mm): is the velocity "
                "controller running and the arm enabled, and does --pose-topic track this arm? arm stopped")
        robot.send_velocity(v[0], v[1])
        tick += _tick(robot)
        robot.sleep_until(tick)


def check_axes(robot, cfg: CheckConfig = CheckConfig(), out=None) -> dict:
    """Step 2 (rigid wrist): each command axis forward ``cfg.travel`` and back, checked.
    Returns ``{axis: {"forward": crawl result, "back": crawl result}}``."""
    robot.set_wrist(False)
    res = {}
    for axis in AXES:
        _say(out, f"[axes] task {axis}: rigid wrist, moving +{1e3 * cfg.travel:g} mm along {axis} at "
                  f"{1e3 * cfg.crawl_speed:g} mm/s; refusing at {1e3 * cfg.wrong_way:g} mm the wrong way")
        fwd = crawl(robot, axis, +1.0, cfg)
        lat = "n/a" if fwd["latency"] is None else f"{fwd['latency']:.3f} s"
        _say(out, f"[axes] task {axis}: moved {1e3 * fwd['moved']:+.2f} mm along {axis} "
                  f"({1e3 * fwd['sideways']:+.2f} mm sideways) in {fwd['time']:.2f} s, first motion after {lat}: OK")
        back = crawl(robot, axis, -1.0, cfg, travel=fwd["moved"])
        _say(out, f"[axes] task {axis}: back {1e3 * back['moved']:.2f} mm: OK")
        res[axis] = {"forward": fwd, "back": back}
    return res


def check_stream(robot, cfg: CheckConfig = CheckConfig(), out=None) -> dict:
    """Step 1 (arm still): pose frame rate and longest gap over ``cfg.stream_time`` s.

    Raises:
      CheckFailed: fewer than 2 frames, or a rate below ``cfg.min_rate_ratio`` of the control rate.
    """
    period = robot.config.period
    _say(out, f"[stream] arm still, counting pose frames for {cfg.stream_time:g} s "
              f"(control rate {1 / period:g} Hz, stale limit {robot.config.stale_after:g} s)")
    p0 = robot.latest_pose()
    _say(out, f"[stream] pose now: y = {1e3 * p0.y:+.1f} mm, z = {1e3 * p0.z:+.1f} mm, alpha = {p0.alpha:+.3f} rad "
              "(task frame; beside and above the hole: y about -10 mm, z 5..20 mm)")
    stamps = []
    t0 = tick = robot.now()
    while robot.now() - t0 < cfg.stream_time:
        p = robot.latest_pose()  # checked: fresh and finite
        if not stamps or p.t > stamps[-1]:
            stamps.append(p.t)
        if robot.simulated:  # time passes only by sleeping: a schedule, not "now + dt" (a model steps whole periods)
            tick += period / 4
            robot.sleep_until(tick)
        else:
            time.sleep(0.002)
    if len(stamps) < 2:
        robot.stop(reason="stream check")
        raise CheckFailed(f"only {len(stamps)} pose frame(s) in {cfg.stream_time:g} s: is the mocap publishing?")
    gaps = np.diff(stamps)
    rate = float(1.0 / np.mean(gaps))
    res = {"rate_hz": rate, "max_gap_s": float(gaps.max()), "frames": len(stamps)}
    margin = robot.config.stale_after - res["max_gap_s"]
    _say(out, f"[stream] {len(stamps)} frames: {rate:.1f} Hz, longest gap {1e3 * res['max_gap_s']:.0f} ms "
              f"({1e3 * margin:.0f} ms below the stale limit)")
    if rate < cfg.min_rate_ratio / period:
        robot.stop(reason="stream check")
        raise CheckFailed(f"the pose stream runs at {rate:.1f} Hz, below the control rate {1 / period:g} Hz: "
                          "lower --rate or speed up the mocap")
    if margin < period:
        _say(out, f"[stream] warning: the longest gap leaves less than one control period below the stale "
                  f"limit; one dropped frame may stop a run (raise --stale-periods)")
    return res


def find_surface(robot, cfg: CheckConfig = CheckConfig(), out=None, pose_interval: float | None = None) -> dict:
    """Step 3 (soft wrist): descend at ``cfg.descent_speed`` until the tip stops while the arm
    still descends (the tip moved less than ``still_ratio`` of the commanded descent over a
    window of ``max(0.4 s, 2.5 pose intervals)``); then back up to the start height.

    Returns:
      ``{"surface_z" (m, task frame), "start": [y, z], "time" (s)}``.

    Raises:
      CheckFailed: no contact within ``cfg.max_descent`` (arm stopped).
    """
    p0 = robot.latest_pose()
    window = max(0.4, 2.5 * (pose_interval or robot.config.period))
    _say(out, f"[surface] soft wrist, descending at {1e3 * cfg.descent_speed:g} mm/s from z = {1e3 * p0.z:.1f} mm "
              f"(y = {1e3 * p0.y:.1f} mm) until the tip stops, at most {1e3 * cfg.max_descent:g} mm")
    if abs(p0.y) < 0.005:
        _say(out, "[surface] warning: the tip is within 5 mm of the hole's y: start beside the hole "
                  "(the approach point is y = -10 mm)")
    robot.set_wrist(True)
    t0 = tick = robot.now()
    hist: list[tuple[float, float]] = []
    started = None
    timeout = 1.5 * cfg.max_descent / cfg.descent_speed + 2 * window
    while True:
        p = robot.latest_pose()
        now = robot.now()
        if not hist or p.t > hist[-1][0]:
            hist.append((p.t, p.z))
        if started is None and p0.z - p.z >= cfg.motion_tol:
            started = now
        if p0.z - p.z > cfg.max_descent or now - t0 > timeout:
            robot.stop(reason="surface: none found")
            raise CheckFailed(f"no surface within {1e3 * (p0.z - p.z):.1f} mm below the start "
                              f"({now - t0:.1f} s): start lower, or check the sign of z in --pose-axes; arm stopped")
        if started is not None and now - started >= window:
            recent = [z for t, z in hist if t >= p.t - window]
            old = [z for t, z in hist if t <= p.t - window]
            if old and recent and (old[-1] - p.z) < cfg.still_ratio * cfg.descent_speed * window:
                surface = float(np.mean(recent))
                break
        robot.send_velocity(2.0 * (p0.y - p.y), -cfg.descent_speed)
        tick += _tick(robot)
        robot.sleep_until(tick)
    robot.stop(reason="surface: contact")
    _say(out, f"[surface] contact: the tip stopped at z = {1e3 * surface:+.2f} mm in the current frame "
              f"after {now - t0:.1f} s; back up to z = {1e3 * p0.z:.1f} mm")
    robot.move_to(p0.y, p0.z, tol=1e-3, timeout=10.0, axes="z")
    robot.set_wrist(False)
    return {"surface_z": surface, "start": [p0.y, p0.z], "time": float(now - t0)}


def run_checks(robot, cfg: CheckConfig = CheckConfig(), out=None) -> dict:
    """Steps 1-3 in order; returns ``{"stream", "axes", "surface"}``. Raises on the first refusal."""
    stream = check_stream(robot, cfg, out)
    axes = check_axes(robot, cfg, out)
    surface = find_surface(robot, cfg, out, pose_interval=1.0 / stream["rate_hz"])
    lat = [a["forward"]["latency"] for a in axes.values() if a["forward"]["latency"] is not None]
    if lat and max(lat) > robot.config.stale_after:
        raise CheckFailed(f"the arm answered a command after {max(lat):.2f} s, longer than the stale limit "
                          f"{robot.config.stale_after:g} s")
    return {"stream": stream, "axes": axes, "surface": surface}


# --------------------------------------------------------------------------- the calibration file


def calibration(results: dict, *, backend: str, control_hz: float, pose_axes: dict | None = None,
                cmd_axes: dict | None = None, hole: tuple | None = None, alpha_offset: float = 0.0) -> dict:
    """The calibration file's contents. For the rosbridge backend the hole is the given one
    moved by the measured surface height along the mocap axis of task z (so that the
    surface reads z = 0); the axis maps are the ones just verified."""
    surface_z = float(results["surface"]["surface_z"])
    data = {"kind": CALIBRATION_KIND, "version": CALIBRATION_VERSION, "backend": backend,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "control_hz": float(control_hz),
            "surface_z_measured": surface_z,
            "pose_rate_hz": results["stream"]["rate_hz"], "max_pose_gap_s": results["stream"]["max_gap_s"],
            "response_latency_s": {a: r["forward"]["latency"] for a, r in results["axes"].items()},
            "checks": results}
    if backend == "rosbridge":
        from .rosbridge import parse_axis

        new_hole = np.asarray(hole, dtype=np.float64) + surface_z * parse_axis(pose_axes["z"])
        data.update({"pose_axes": dict(pose_axes), "cmd_axes": dict(cmd_axes), "hole_given": list(map(float, hole)),
                     "hole": [float(v) for v in new_hole], "alpha_offset": float(alpha_offset)})
    return data


def write_calibration(path, data: dict) -> None:
    """Atomically (temp file + rename): a reader sees the old file or the whole new one."""
    from softpeg_jax.fileio import atomic_write_json

    atomic_write_json(path, data)


def read_calibration(path, backend: str) -> dict:
    """A calibration file written by :func:`write_calibration` for ``backend``.

    Raises:
      ValueError: not readable, not a calibration file, or measured on another backend.
    """
    import json
    from pathlib import Path

    from .rosbridge import parse_axis

    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except FileNotFoundError:
        raise ValueError(f"no calibration file {path} (write one with softpeg robot check --out FILE)") \
            from None
    except (OSError, ValueError) as e:
        raise ValueError(f"{path} is not a readable calibration file: {e}") from None
    if not isinstance(data, dict) or data.get("kind") != CALIBRATION_KIND:
        raise ValueError(f"{path} is not a softpeg robot calibration file")
    if data.get("version") != CALIBRATION_VERSION:
        raise ValueError(f"{path}: calibration version {data.get('version')!r}, expected {CALIBRATION_VERSION}")
    if data.get("backend") != backend:
        raise ValueError(f"{path} was measured on the {data.get('backend')} backend, not {backend}")
    if backend == "rosbridge":
        try:
            hole = [float(v) for v in data["hole"]]
            if len(hole) != 3 or not all(math.isfinite(v) for v in hole):
                raise ValueError("hole")
            for key, names in (("pose_axes", ("y", "z", "alpha")), ("cmd_axes", ("y", "z"))):
                if set(data[key]) != set(names):
                    raise ValueError(key)
                for v in data[key].values():
                    parse_axis(v)
            if not math.isfinite(float(data["alpha_offset"])):
                raise ValueError("alpha_offset")
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{path}: bad or missing {e} in the calibration") from None
    return data
