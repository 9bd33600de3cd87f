"""The checks of ``softpeg robot`` flags and policy folder, before anything heavy is imported.

:func:`check_args` runs them in order and returns the first problem (one line, led
by the flag that sets the offending setting where there is one), or None; on the
way it applies ``--calibration FILE`` (:func:`apply_calibration`) and fills in the
rate, variant and horizons from the policy folder (:func:`resolve`). No jax.
"""

from __future__ import annotations

DEFAULT_RATE = 5.0  # Hz, the paper's UR5 (and robot learn's default)

# settings (SafetyConfig / RosbridgeConfig fields) -> the flag that sets them
FLAGS = {"period": "--rate", "v_max": "--v-max", "a_max": "--a-max", "stale_periods": "--stale-periods",
         "workspace": "--workspace", "pose_axes": "--pose-axes", "cmd_axes": "--cmd-axes", "port": "--port",
         "host": "--host", "connect_timeout": "--connect-timeout", "hole_position": "--hole",
         "alpha_offset": "--alpha-offset", "cmd_type": "--cmd-type", "ros_version": "--ros-version"}


def check_args(args) -> str | None:
    """Every check of ``args`` that needs no arm, in order: the calibration file, the
    rosbridge frames, the subcommand's own flags, the policy folder, the safety limits.
    Returns the first problem, or None."""
    checks = {"run": check_run_args, "learn": check_learn_args, "check": check_check_args}
    pre = apply_calibration(args)
    if pre is None:
        pre = _check_frames(args)
    if pre is None:
        pre = checks[args.robot_command](args)
    if pre is None:
        pre = resolve(args)
    if pre is None:
        pre = _check_limits(args)
    return pre


def safety_config(args):
    """The :class:`~.safety_limits.SafetyConfig` of the parsed flags (ConfigError if a limit is bad)."""
    from softpeg_jax.robot.safety_limits import SafetyConfig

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
        safety_config(args)
    except ValueError as e:
        return _flag_error(e)
    return None


def apply_calibration(args) -> str | None:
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


def check_check_args(args) -> str | None:
    """``robot check``'s own flags: a backend that responds, a file to write (not a folder)."""
    if args.backend == "replay":
        return "--backend replay cannot be checked (a replay does not respond to commands): sim or rosbridge"
    import os

    if os.path.isdir(args.out):
        return f"--out {args.out} is a folder; give the calibration file's path"
    return None


def check_run_args(args) -> str | None:
    """``robot run``'s own flags: a policy folder or ``--untrained`` (never on a real arm), the
    replay log and ``--out``."""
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


def check_learn_args(args) -> str | None:
    """``robot learn``'s own flags: a backend that responds, the folders of ``--run`` and ``--out``."""
    import os

    if args.backend == "replay":
        return "learning needs an arm that responds to commands: --backend sim or rosbridge, not replay"
    if args.run_dir is not None and not os.path.isdir(args.run_dir):
        return f"run folder {args.run_dir} does not exist"
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        return f"--out {args.out} exists and is not a folder"
    return None


def resolve(args) -> str | None:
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
