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

The parser and :func:`run` are here; the flags are checked in :mod:`.cli_args`,
each subcommand runs in its own module (:mod:`.cli_run`, :mod:`.cli_learn`,
:mod:`.cli_check`), and :mod:`.cli_outcome` reports how it ended.
"""

from __future__ import annotations

import argparse
import math
import sys

from softpeg_jax.cli import DefaultsHelpFormatter, nonnegative_int, positive_float, positive_int
from softpeg_jax.names import LEARNED, VARIANTS

from softpeg_jax.robot.cli_args import DEFAULT_RATE, check_args, rosbridge_config, safety_config

BACKENDS = ("sim", "rosbridge", "replay")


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
        pre = check_args(args)
        if pre is not None:
            return _err(pre)
        import jax

        jax.config.update("jax_enable_x64", True)  # the policies and GPs are float64
        from softpeg_jax.robot import cli_check, cli_learn, cli_run
        from softpeg_jax.robot.interface import ConnectionFailed, RobotError

        # everything that can be checked without the arm is checked (and compiled) before connecting
        try:
            safety = safety_config(args)
            prepare = {"run": cli_run.prepare, "learn": cli_learn.prepare, "check": cli_check.prepare}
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
