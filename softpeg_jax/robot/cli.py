"""``softpeg robot run|learn``: the skill graph or PILCO learning on an arm (sim, ROS, replay).

Top-level imports stay light (argparse only): ``--help`` and every check of the
arguments and of the policy folder run before jax or MJX are imported; the
backends and jax load in :func:`run`.

``softpeg robot check`` is the guided bring-up (:mod:`.bringup`): pose stream,
command axes, surface height; it writes the calibration file that ``run`` and
``learn`` take with ``--calibration FILE``.

Exit codes: 0 success, 1 a primitive failed all its attempts, 2 bad input or an
unreachable bridge (one line on stderr), 3 the safety layer stopped the run
(a :class:`~.interface.RobotError`; for ``check``: a check refused), 4 an error
outside the adapter, 130 Ctrl-C; whatever ended the run, 5 when the zero-velocity
command was sent but the arm's state did not confirm the stop, 6 when it could not
be sent at all (the arm's own controller timeout must stop it).
"""

from __future__ import annotations

import argparse
import math
import sys

from softpeg_jax.cli import DefaultsHelpFormatter, nonnegative_int, positive_float, positive_int
from softpeg_jax.names import LEARNED, VARIANTS

BACKENDS = ("sim", "rosbridge", "replay")
DEFAULT_RATE = 5.0  # Hz, the paper's UR5 (and robot learn's default)


EXIT_NOT_CONFIRMED = 5  # the zero velocity was sent; the arm's state did not confirm the stop
EXIT_NOT_DELIVERED = 6  # the zero velocity could not be sent

# settings (SafetyConfig / RosbridgeConfig fields) -> the flag that sets them
FLAGS = {"period": "--rate", "v_max": "--v-max", "a_max": "--a-max", "stale_periods": "--stale-periods",
         "workspace": "--workspace", "pose_axes": "--pose-axes", "cmd_axes": "--cmd-axes", "port": "--port",
         "host": "--host", "connect_timeout": "--connect-timeout", "hole_position": "--hole",
         "alpha_offset": "--alpha-offset", "cmd_type": "--cmd-type", "ros_version": "--ros-version"}


def _floats(n: int, what: str = ""):
    """argparse type: ``n`` comma-separated finite numbers (argparse names the flag)."""
    def parse(text: str) -> tuple[float, ...]:
        try:
            vals = tuple(float(v) for v in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got {text!r}") from None
        if len(vals) != n:
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got {len(vals)} in {text!r}")
        if not all(math.isfinite(v) for v in vals):
            raise argparse.ArgumentTypeError(f"expected finite numbers, got {text!r}")
        return vals
    return parse


def _axes(keys: tuple[str, ...]):
    """argparse type: ``k=AXIS`` for every one of ``keys`` exactly once (a partial mapping is refused)."""
    want = ",".join(k + "=AXIS" for k in keys)

    def parse(text: str) -> dict:
        out = {}
        for part in text.split(","):
            k, _, v = part.partition("=")
            k, v = k.strip(), v.strip()
            if k not in keys or not v or k in out:
                raise argparse.ArgumentTypeError(f"expected {want}, got {text!r}")
            out[k] = v
        missing = [k for k in keys if k not in out]
        if missing:
            raise argparse.ArgumentTypeError(f"expected {want} (every axis named), got {text!r}: "
                                             f"missing {', '.join(missing)}")
        from softpeg_jax.robot.rosbridge import parse_axis

        try:
            for v in out.values():
                parse_axis(v)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None
        return out
    return parse


def _int_in(lo: int, hi: int | None, what: str):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer {what}, got {text!r}") from None
        if v < lo or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"expected an integer {what}, got {v}")
        return v
    return parse


_port = _int_in(1, 65535, "port in 1..65535")


def _horizon_kv(text: str) -> tuple[str, int]:
    name, _, t = text.partition("=")
    if name not in LEARNED or not t.isdigit() or int(t) < 1:
        raise argparse.ArgumentTypeError(f"expected PRIMITIVE=T with fit, align or insertion and T >= 1, got {text!r}")
    return name, int(t)


def _common(p: argparse.ArgumentParser) -> None:
    from softpeg_jax.cli import finite_float, positive_float, seed_int

    p.add_argument("--backend", choices=BACKENDS, required=True, help="which arm")
    p.add_argument("--rate", type=positive_float, default=None,
                   help=f"control rate, Hz (default: the policies' training rate, else {DEFAULT_RATE:g})")
    p.add_argument("--seed", type=seed_int, default=0, help="sim backend start noise / random trials")
    p.add_argument("--obs-noise", action="store_true", help="sim backend: add the model's observation noise")
    s = p.add_argument_group("safety (always on)")
    s.add_argument("--v-max", type=_floats(2, "--v-max"), default=(0.03, 0.03), help="m/s per axis: ydot,zdot")
    s.add_argument("--a-max", type=_floats(2, "--a-max"), default=(0.3, 0.3), help="m/s^2 per axis")
    s.add_argument("--workspace", type=_floats(6, "--workspace"), default=(-0.06, 0.06, -0.03, 0.10, -0.8, 0.8),
                   help="box ylo,yhi,zlo,zhi,alo,ahi in the task frame (m, rad)")
    s.add_argument("--stale-periods", type=positive_float, default=3.0,
                   help="watchdog: stop when the pose is older than this many control periods (3: one "
                        "dropped frame leaves a period of margin)")
    s.add_argument("--first-pose-timeout", type=positive_float, default=5.0,
                   help="s to wait after connecting for the first fresh pose")
    r = p.add_argument_group("rosbridge backend")
    r.add_argument("--host", default="localhost", help="rosbridge host")
    r.add_argument("--port", type=_port, default=9090, help="rosbridge websocket port")
    r.add_argument("--connect-timeout", type=positive_float, default=5.0, help="s to wait for the connection")
    r.add_argument("--pose-topic", default="/mocap_node/gripper/pose", help="geometry_msgs/PoseStamped topic")
    r.add_argument("--cmd-topic", default="/servo_server/delta_twist_cmds", help="twist command topic")
    r.add_argument("--cmd-type", default="geometry_msgs/TwistStamped",
                   help="geometry_msgs/Twist or geometry_msgs/TwistStamped (ROS 2: geometry_msgs/msg/...)")
    r.add_argument("--cmd-frame", default="base_link", help="header.frame_id of a TwistStamped")
    r.add_argument("--wrist-service", default="/compliant_wrist/set_soft", help="std_srvs/SetBool, data=true: soft")
    r.add_argument("--stop-service", default=None, help="optional std_srvs/Trigger called on every stop")
    r.add_argument("--pose-axes", type=_axes(("y", "z", "alpha")), default={"y": "+x", "z": "+z", "alpha": "+y"},
                   metavar="y=AX,z=AX,alpha=AX", help="mocap frame -> task frame, all three axes")
    r.add_argument("--cmd-axes", type=_axes(("y", "z")), default={"y": "+x", "z": "+z"},
                   metavar="y=AX,z=AX", help="task frame -> twist frame, both axes")
    r.add_argument("--hole", type=_floats(3, "--hole"), default=(0.0, 0.0, 0.0),
                   help="hole centre in the mocap frame x,y,z (m)")
    r.add_argument("--alpha-offset", type=finite_float, default=0.0, help="rad subtracted from the measured alpha")
    r.add_argument("--ros-version", type=int, choices=(1, 2), default=1, help="TwistStamped stamp layout")


def _calibration_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--calibration", metavar="FILE",
                   help="calibration file of softpeg robot check: its hole, --pose-axes, --cmd-axes and "
                        "--alpha-offset are used (a different explicit flag is refused)")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("robot", help="run the skill graph or learn a primitive on an arm (sim / ROS / replay)",
                       formatter_class=DefaultsHelpFormatter)
    rsub = p.add_subparsers(dest="robot_command", required=True, metavar="{check,run,learn}")

    c = rsub.add_parser("check", help="guided bring-up: pose stream, command axes (rigid, crawl), surface "
                                      "height (soft, guarded descent); writes a calibration file",
                        formatter_class=DefaultsHelpFormatter)
    _common(c)
    c.add_argument("--out", default="robot_calibration.json", metavar="FILE",
                   help="calibration file to write (atomically; only when every check passed)")
    c.add_argument("--crawl-speed", type=positive_float, default=0.005, help="m/s of the axis check")
    c.add_argument("--travel", type=positive_float, default=0.003, help="m each command axis is moved (and back)")
    c.add_argument("--descent-speed", type=positive_float, default=0.002, help="m/s of the guarded descent")
    c.add_argument("--max-descent", type=positive_float, default=0.03,
                   help="m below the start: no surface there stops the check")

    r = rsub.add_parser("run", help="run approach -> contact -> fit -> align -> insertion with trained policies",
                        formatter_class=DefaultsHelpFormatter)
    _common(r)
    r.add_argument("--run", dest="run_dir",
                   help="policy folder: a training run (softpeg sweep --out) or a robot learning session "
                        "(softpeg robot learn --out)")
    r.add_argument("--untrained", action="store_true",
                   help="sim/replay only: untrained RBF policies instead of --run (pipeline smoke test)")
    r.add_argument("--session", type=nonnegative_int, default=0, help="which training session's policies to restore")
    r.add_argument("--position-only", action=argparse.BooleanOptionalAction, default=None,
                   help="deploy the low_pos variant (positions only) / the low variant (default: low if "
                        "the folder trained it, else low_pos)")
    r.add_argument("--retries", type=nonnegative_int, default=2, help="retries per primitive after a failed attempt")
    r.add_argument("--continue-on-failure", action="store_true",
                   help="run every primitive even after one failed (evaluation)")
    r.add_argument("--horizon", type=_horizon_kv, action="append", default=[], metavar="PRIM=T",
                   help="override a primitive's T, e.g. --horizon insertion=15 (repeatable; default: the "
                        "folder's horizons)")
    r.add_argument("--replay", dest="replay_log", help="replay backend: robot_log.jsonl (or its folder) to play back")
    r.add_argument("--out", help="folder for robot_log.jsonl and summary.json (default robot_runs/<UTC time>)")
    _calibration_flag(r)

    lp = rsub.add_parser("learn", help="PILCO for one primitive on the arm, one trial at a time (resumable)",
                         formatter_class=DefaultsHelpFormatter)
    _common(lp)
    lp.add_argument("--primitive", required=True, choices=LEARNED, help="what to learn")
    lp.add_argument("--out", required=True, help="session folder (re-run with the same --out to resume)")
    lp.add_argument("--random-trials", type=positive_int, default=1, help="random trials first")
    lp.add_argument("--trials", type=nonnegative_int, default=5, help="learning trials")
    lp.add_argument("--horizon", type=positive_int, help="T (default: the paper's 10/10/15)")
    lp.add_argument("--variant", choices=VARIANTS, default="low_pos",
                    help="state/action dims learned")
    lp.add_argument("--run", dest="run_dir",
                    help="policy folder for earlier primitives not learned in --out (a training run or a session)")
    lp.add_argument("--n-basis", type=positive_int, default=10, help="RBF basis functions")
    lp.add_argument("--gp-steps", type=positive_int, default=100, help="GP fit Adam steps")
    lp.add_argument("--opt-steps", type=positive_int, default=50, help="policy optimisation steps")
    lp.add_argument("--opt-restarts", type=positive_int, default=2, help="policy optimisation restarts")
    _calibration_flag(lp)


# --------------------------------------------------------------------------- run


def _err(msg: str) -> int:
    print(f"softpeg robot: error: {msg}", file=sys.stderr)
    return 2


def _safety(args):
    from softpeg_jax.robot.safety import SafetyConfig

    w = args.workspace
    return SafetyConfig(period=1.0 / args.rate, v_max=tuple(args.v_max), a_max=tuple(args.a_max),
                        box_low=(w[0], w[2], w[4]), box_high=(w[1], w[3], w[5]), stale_periods=args.stale_periods)


def rosbridge_config(args):
    """The :class:`~.rosbridge.RosbridgeConfig` of the parsed flags (ValueError if inconsistent)."""
    from softpeg_jax.robot.rosbridge import RosbridgeConfig

    pa, ca = args.pose_axes, args.cmd_axes
    return RosbridgeConfig(
        host=args.host, port=args.port, connect_timeout=args.connect_timeout, pose_topic=args.pose_topic,
        cmd_topic=args.cmd_topic, cmd_type=args.cmd_type, cmd_frame=args.cmd_frame,
        wrist_service=args.wrist_service, stop_service=args.stop_service,
        pose_y_axis=pa["y"], pose_z_axis=pa["z"], alpha_axis=pa["alpha"],
        cmd_y_axis=ca["y"], cmd_z_axis=ca["z"], hole_position=tuple(args.hole),
        alpha_offset=args.alpha_offset, ros_version=args.ros_version)


def make_backend(args):
    """Connect the backend of ``args.backend``.

    Raises:
      ConnectionFailed: the bridge is unreachable; ValueError, FileNotFoundError: bad input.
    """
    if args.backend == "sim":
        from softpeg_jax.robot.sim import SimBackend

        return SimBackend(control_hz=args.rate, seed=args.seed, obs_noise=args.obs_noise)
    if args.backend == "rosbridge":
        from softpeg_jax.robot.rosbridge import RosbridgeBackend

        return RosbridgeBackend(rosbridge_config(args))
    from softpeg_jax.robot.replay import ReplayBackend

    if not getattr(args, "replay_log", None):
        raise ValueError("--backend replay needs --replay LOG (a robot_log.jsonl or its folder)")
    return ReplayBackend(args.replay_log)


def run(args: argparse.Namespace) -> int:
    """``softpeg robot run|learn``; returns the exit code (see the module docstring)."""
    try:
        checks = {"run": _check_run_args, "learn": _check_learn_args, "check": _check_check_args}
        pre = _apply_calibration(args)
        if pre is None:
            pre = _check_frames(args)
        if pre is None:
            pre = checks[args.robot_command](args)
        if pre is None:
            pre = _resolve(args)
        if pre is None:
            pre = _check_limits(args)
        if pre is not None:
            return _err(pre)
        import jax

        jax.config.update("jax_enable_x64", True)  # the policies and GPs are float64
        from softpeg_jax.robot.interface import ConnectionFailed, RobotError

        # everything that can be checked without the arm is checked (and compiled) before connecting
        try:
            safety = _safety(args)
            prepare = {"run": _prepare_graph, "learn": _prepare_learn, "check": _prepare_check}
            job = prepare[args.robot_command](args)
        except (RobotError, ValueError, FileNotFoundError) as e:
            return _err(str(e))
        try:
            backend = make_backend(args)
        except (ConnectionFailed, FileNotFoundError, ValueError) as e:
            return _err(str(e))
        try:
            return job(backend, safety)
        finally:
            try:
                backend.close()
            except Exception as e:  # noqa: BLE001 - report, keep the first error
                print(f"softpeg robot: warning: closing the backend: {type(e).__name__}: {e}", file=sys.stderr)
    except KeyboardInterrupt:  # before the arm was connected, or while closing
        print("softpeg robot: interrupted (Ctrl-C)", file=sys.stderr)
        return 130


def _flag_error(e: ValueError) -> str:
    """A config error, led by the flag that sets the offending setting."""
    flag = FLAGS.get(getattr(e, "field", None))
    return f"{flag}: {e}" if flag else str(e)


def _check_frames(args) -> str | None:
    """The rosbridge settings (frames, port, ...), checked first; the message names the flag."""
    try:
        if args.backend == "rosbridge":
            rosbridge_config(args)
    except ValueError as e:
        return _flag_error(e)
    return None


def _check_limits(args) -> str | None:
    """The safety limits (once the rate is known), checked before anything heavy is imported;
    the message names the flag."""
    try:
        _safety(args)
    except ValueError as e:
        return _flag_error(e)
    return None


def _apply_calibration(args) -> str | None:
    """``--calibration FILE``: its hole, axis maps and alpha offset replace the flags' defaults;
    an explicit flag that differs is refused."""
    path = getattr(args, "calibration", None)
    if path is None:
        return None
    from softpeg_jax.robot.bringup import read_calibration

    try:
        cal = read_calibration(path, args.backend)
    except ValueError as e:
        return f"--calibration: {e}"
    if args.backend != "rosbridge":
        args.calibration_data = cal
        return None
    defaults = {"hole": (0.0, 0.0, 0.0), "pose_axes": {"y": "+x", "z": "+z", "alpha": "+y"},
                "cmd_axes": {"y": "+x", "z": "+z"}, "alpha_offset": 0.0}
    for dest, flag in (("hole", "--hole"), ("pose_axes", "--pose-axes"), ("cmd_axes", "--cmd-axes"),
                       ("alpha_offset", "--alpha-offset")):
        given, measured = getattr(args, dest), cal[dest]
        if dest == "hole":
            given, measured = tuple(given), tuple(float(v) for v in measured)
        if given != defaults[dest] and given != measured:
            return (f"{flag} differs from the calibration {path} ({measured}); drop {flag} or run "
                    "softpeg robot check again")
        setattr(args, dest, measured)
    args.calibration_data = cal
    return None


def _check_check_args(args) -> str | None:
    if args.backend == "replay":
        return "--backend replay cannot be checked (a replay does not respond to commands): sim or rosbridge"
    import os

    if os.path.isdir(args.out):
        return f"--out {args.out} is a folder; give the calibration file's path"
    return None


def _check_run_args(args) -> str | None:
    import os

    if args.run_dir is None and not args.untrained:
        return "--run DIR is required (a training run folder), or --untrained for a sim/replay smoke test"
    if args.run_dir is not None and args.untrained:
        return "--run and --untrained are exclusive"
    if args.untrained and args.backend == "rosbridge":
        return "--untrained policies are refused on a real arm (--backend rosbridge)"
    if args.run_dir is not None and not os.path.isdir(args.run_dir):
        return f"run folder {args.run_dir} does not exist"
    if args.backend == "replay" and not args.replay_log:
        return "--backend replay needs --replay LOG (a robot_log.jsonl or its folder)"
    if args.backend == "replay" and args.out and os.path.exists(args.replay_log):
        source = args.replay_log if os.path.isdir(args.replay_log) else os.path.dirname(args.replay_log) or "."
        if os.path.realpath(args.out) == os.path.realpath(source):
            return (f"--out {args.out} is the folder of the log being replayed; "
                    "choose another --out (the replay would append to its own source)")
    return None


def _check_learn_args(args) -> str | None:
    import os

    if args.backend == "replay":
        return "learning needs an arm that responds to commands: --backend sim or rosbridge, not replay"
    if args.run_dir is not None and not os.path.isdir(args.run_dir):
        return f"run folder {args.run_dir} does not exist"
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        return f"--out {args.out} exists and is not a folder"
    return None


def _resolve(args) -> str | None:
    """Fill in the rate (and, for run, the variant and horizons) from the policy folder's
    training settings; a mismatch with an explicit flag is an error. No jax."""
    from softpeg_jax.robot.runinfo import choose_variant, read_run_settings

    args.settings = None
    if args.robot_command == "check":
        args.rate = DEFAULT_RATE if args.rate is None else args.rate
        return None
    if args.robot_command == "learn":
        rates = []
        try:
            from softpeg_jax.robot.runinfo import is_learn_folder

            if is_learn_folder(args.out):
                rates.append(read_run_settings(args.out).control_hz)
            if args.run_dir is not None:
                rates.append(read_run_settings(args.run_dir).control_hz)
        except (ValueError, FileNotFoundError) as e:
            return str(e)
        if args.rate is None:
            args.rate = rates[0] if rates else DEFAULT_RATE
        return None
    args.horizons = dict(args.horizon)
    if args.untrained:
        args.rate = DEFAULT_RATE if args.rate is None else args.rate
        args.variant = "low_pos" if args.position_only else "low"
        return None
    try:
        st = read_run_settings(args.run_dir)
        args.variant = choose_variant(st, args.position_only)
    except (ValueError, FileNotFoundError) as e:
        return str(e)
    if args.rate is not None and abs(args.rate - st.control_hz) > 1e-9:
        return (f"--rate {args.rate:g} Hz does not match {args.run_dir}, trained at {st.control_hz:g} Hz: "
                f"drop --rate (it runs at the training rate) or deploy policies trained at {args.rate:g} Hz")
    args.rate = st.control_hz
    args.horizons = {**st.horizons, **args.horizons}
    args.settings = st
    return None


def _prepare_graph(args):
    from softpeg_jax.robot import skills

    cfg = skills.SkillConfig(rate=args.rate, position_only=args.variant == "low_pos", max_retries=args.retries,
                             horizons=args.horizons, on_failure="continue" if args.continue_on_failure else "stop")
    if args.untrained:
        from softpeg_jax.robot.policies import fresh_policies

        pols = fresh_policies(cfg.variant, seed=args.seed)
    else:
        from softpeg_jax.robot.policies import load_policies

        pols = load_policies(args.run_dir, args.settings, cfg.variant, session=args.session)
    return lambda backend, safety: _run_graph(args, backend, safety, cfg, pols)


def _outside(e: BaseException) -> str:
    from softpeg_jax.robot.interface import RobotError

    return "" if isinstance(e, (RobotError, KeyboardInterrupt)) else " after an error outside the adapter"


def _stop_state(robot) -> tuple[str, int | None]:
    """What the last stop achieved, and the exit code that overrides the run's (None: keep it)."""
    if robot is None or robot.stop_delivered is None:
        return "stopped before any command", None
    if robot.stop_delivered is False:
        return ("zero velocity NOT delivered, the arm's own controller timeout must stop it "
                f"({robot.stop_error})"), EXIT_NOT_DELIVERED
    if robot.stop_confirmed is False:
        at = ""
        if robot.stop_sent_at is not None and robot.started_at is not None:
            at = f" at t = {robot.stop_sent_at - robot.started_at:.2f} s"
        return f"zero velocity sent{at}, not confirmed ({robot.stop_confirm_detail})", EXIT_NOT_CONFIRMED
    if robot.stop_confirmed:
        return f"arm stopped (confirmed: {robot.stop_confirm_detail})", None
    return "arm stopped (zero velocity sent)", None


def _stopped(robot, e: BaseException, log_path, extra: str = "") -> str:
    """The one-line report of a run that ended on ``e``: what the last stop achieved."""
    what = "interrupted (Ctrl-C)" if isinstance(e, KeyboardInterrupt) else f"{type(e).__name__}: {e}"
    if robot is not None:  # the head says what the stop achieved (the exception's own "arm stopped" would not)
        what = what.removesuffix("; arm stopped")
    head, _ = _stop_state(robot)
    if robot is not None and robot.stop_delivered is False and robot.stop_error == what:
        head = "zero velocity NOT delivered, the arm's own controller timeout must stop it"  # said once
    return f"softpeg robot: {head}{_outside(e)}: {what}{extra} (log: {log_path})"


def _code(e: BaseException, robot=None) -> int:
    from softpeg_jax.robot.interface import RobotError

    code = 130 if isinstance(e, KeyboardInterrupt) else 3 if isinstance(e, RobotError) else 4
    return _stop_state(robot)[1] or code


def _normal_end(robot, code: int, log_path) -> int:
    """A run that ended without an error: its code, unless the final stop is not confirmed."""
    head, override = _stop_state(robot)
    if override is not None:
        print(f"softpeg robot: warning: {head} (log: {log_path})", file=sys.stderr)
        return override
    return code


def _run_graph(args, backend, safety, cfg, pols) -> int:
    import time
    from pathlib import Path

    from softpeg_jax.robot import skills
    from softpeg_jax.fileio import atomic_write_json
    from softpeg_jax.robot.runlog import RunLog
    from softpeg_jax.robot.safety import SafeRobot

    out = Path(args.out or Path("robot_runs") / time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()))
    log = RunLog(out / "robot_log.jsonl")
    robot = SafeRobot(backend, safety, log, first_pose_timeout=getattr(args, "first_pose_timeout", 5.0))
    try:
        with robot:
            log.event(robot.now(), "policies", sources={p: lp.source for p, lp in pols.items()},
                      rate=args.rate, position_only=cfg.position_only)
            res = skills.run_robot_skill_graph(robot, {p: lp.controller for p, lp in pols.items()},
                                               skills.horizons_for(pols, cfg), cfg)
    except (Exception, KeyboardInterrupt) as e:  # noqa: BLE001 - the safety layer's (3) or another error (4)
        stopped = "KeyboardInterrupt" if isinstance(e, KeyboardInterrupt) else type(e).__name__
        atomic_write_json(out / "summary.json", {
            "success": False, "stopped": stopped,
            "message": "interrupted (Ctrl-C)" if isinstance(e, KeyboardInterrupt) else str(e),
            "stop_delivered": robot.stop_delivered, "stop_error": robot.stop_error,
            "stop_confirmed": robot.stop_confirmed, "stop_confirm_detail": robot.stop_confirm_detail,
            "stop_sent_at": _since_start(robot)})
        print(_stopped(robot, e, log.path), file=sys.stderr)
        return _code(e, robot)
    finally:
        log.close()
    summary = {"success": res.success, "failed_at": res.failed_at, "attempts": res.attempts,
               "primitives": [{"name": r.name, "status": r.status, "n_steps": r.n_steps, "reason": r.reason,
                               "final_obs": r.obs[-1].tolist() if len(r.obs) else None} for r in res.results],
               "stop_delivered": robot.stop_delivered, "stop_confirmed": robot.stop_confirmed,
               "stop_confirm_detail": robot.stop_confirm_detail}
    atomic_write_json(out / "summary.json", summary)
    why = ""
    if not res.success:
        last = [r for r in res.results if r.name == res.failed_at]
        why = f" ({last[-1].reason})" if last and last[-1].reason else ""
    print(f"skill graph {'succeeded' if res.success else 'failed at ' + str(res.failed_at) + why}; "
          f"attempts {res.attempts}; log {log.path}")
    return _normal_end(robot, 0 if res.success else 1, log.path)


def _since_start(robot):
    if robot.stop_sent_at is None or robot.started_at is None:
        return None
    return robot.stop_sent_at - robot.started_at


def _prepare_learn(args):
    from softpeg_jax.robot import skills
    from softpeg_jax.robot.learn import LearnConfig, RobotLearner
    from softpeg_jax.robot.policies import earlier_policies

    lcfg = LearnConfig(primitive=args.primitive, variant=args.variant, random_trials=args.random_trials,
                       trials=args.trials, horizon=args.horizon, seed=args.seed, n_basis=args.n_basis,
                       gp_steps=args.gp_steps, opt_steps=args.opt_steps, opt_restarts=args.opt_restarts)
    cfg = skills.SkillConfig(rate=args.rate, position_only=args.variant.endswith("_pos"))
    horizons: dict = {}
    learner = RobotLearner(args.out, lcfg, control_hz=args.rate)  # checks a saved session; writes nothing
    prev = earlier_policies(args.primitive, args.out, args.run_dir, args.variant, horizons, control_hz=args.rate)
    return lambda backend, safety: _learn(args, backend, safety, learner, prev, horizons, cfg)


def _learn(args, backend, safety, learner, prev, horizons, cfg) -> int:
    from pathlib import Path

    from softpeg_jax.robot.runlog import RunLog
    from softpeg_jax.robot.safety import SafeRobot

    log = RunLog(Path(args.out) / "robot_log.jsonl")
    robot = SafeRobot(backend, safety, log, first_pose_timeout=getattr(args, "first_pose_timeout", 5.0))
    try:
        with robot:
            while True:
                info = learner.run_next_trial(robot, prev, horizons, cfg)
                if info is None:
                    break
                print(f"{args.primitive} trial {info['trial']} ({info['kind']}): {info['status']}, "
                      f"error {info['error']:.4g}, predicted return {info['predicted_return']:.4g}", flush=True)
    except (Exception, KeyboardInterrupt) as e:  # noqa: BLE001 - the safety layer's (3) or another error (4)
        print(_stopped(robot, e, log.path, "; saved trials are kept, re-run to resume"), file=sys.stderr)
        return _code(e, robot)
    finally:
        log.close()
    print(f"{args.primitive}: {learner.cfg.n_total} trials in {learner.dir}")
    return _normal_end(robot, 0, log.path)


def _prepare_check(args):
    from softpeg_jax.robot.bringup import CheckConfig

    ccfg = CheckConfig(crawl_speed=args.crawl_speed, travel=args.travel, descent_speed=args.descent_speed,
                       max_descent=args.max_descent)  # each checked > 0 by its flag
    return lambda backend, safety: _check(args, backend, safety, ccfg)


def _check(args, backend, safety, ccfg) -> int:
    """``softpeg robot check``: the bring-up steps, then the calibration file (only if all passed)."""
    from pathlib import Path

    from softpeg_jax.robot import bringup
    from softpeg_jax.robot.runlog import RunLog
    from softpeg_jax.robot.safety import SafeRobot

    out = Path(args.out)
    log = RunLog(out.with_name(out.stem + "_log.jsonl"))
    robot = SafeRobot(backend, safety, log, first_pose_timeout=args.first_pose_timeout)
    print(f"softpeg robot check: {args.backend} backend, control rate {args.rate:g} Hz; Ctrl-C stops the arm",
          flush=True)
    try:
        with robot:
            results = bringup.run_checks(robot, ccfg)
    except (Exception, KeyboardInterrupt) as e:  # noqa: BLE001 - a refused check (3) or another error (4)
        print(_stopped(robot, e, log.path, f"; no calibration written to {out}"), file=sys.stderr)
        return _code(e, robot)
    finally:
        log.close()
    extra = {}
    if args.backend == "rosbridge":
        extra = {"pose_axes": args.pose_axes, "cmd_axes": args.cmd_axes, "hole": tuple(args.hole),
                 "alpha_offset": args.alpha_offset}
    data = bringup.calibration(results, backend=args.backend, control_hz=args.rate, **extra)
    head, override = _stop_state(robot)
    if override is not None:  # the checks passed, but the arm's state did not confirm the final stop
        print(f"softpeg robot: warning: {head}; no calibration written to {out} (log: {log.path})",
              file=sys.stderr)
        return override
    out.parent.mkdir(parents=True, exist_ok=True)
    bringup.write_calibration(out, data)
    dz = 1e3 * data["surface_z_measured"]
    hole = f"; hole corrected to {','.join(f'{v:.4f}' for v in data['hole'])} (--hole)" if "hole" in data else ""
    print(f"all checks passed: surface at z = {dz:+.2f} mm in the given frame{hole}; calibration written to {out} "
          f"(use: --calibration {out})")
    if abs(dz) > 0.5 and "hole" not in data:
        print("note: the surface is more than 0.5 mm from z = 0: fit's pre-condition needs the hole height "
              "to 0.5 mm", file=sys.stderr)
    return 0
