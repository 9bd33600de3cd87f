"""How a ``softpeg robot`` command ended: what the last stop achieved, the exit code, the one-line report."""

from __future__ import annotations

import sys

EXIT_NOT_CONFIRMED = 5  # the zero velocity was sent; the arm's state did not confirm the stop
EXIT_NOT_DELIVERED = 6  # the zero velocity could not be sent


def _outside(e: BaseException) -> str:
    from softpeg_jax.robot.interface import RobotError

    return "" if isinstance(e, (RobotError, KeyboardInterrupt)) else " after an error outside the adapter"


def stop_state(robot) -> tuple[str, int | None]:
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


def stopped(robot, e: BaseException, log_path, extra: str = "") -> str:
    """The one-line report of a run that ended on ``e``: what the last stop achieved."""
    what = "interrupted (Ctrl-C)" if isinstance(e, KeyboardInterrupt) else f"{type(e).__name__}: {e}"
    if robot is not None:  # the head says what the stop achieved (the exception's own "arm stopped" would not)
        what = what.removesuffix("; arm stopped")
    head, _ = stop_state(robot)
    if robot is not None and robot.stop_delivered is False and robot.stop_error == what:
        head = "zero velocity NOT delivered, the arm's own controller timeout must stop it"  # said once
    return f"softpeg robot: {head}{_outside(e)}: {what}{extra} (log: {log_path})"


def exit_code(e: BaseException, robot=None) -> int:
    from softpeg_jax.robot.interface import RobotError

    code = 130 if isinstance(e, KeyboardInterrupt) else 3 if isinstance(e, RobotError) else 4
    return stop_state(robot)[1] or code


def normal_end(robot, code: int, log_path) -> int:
    """A run that ended without an error: its code, unless the final stop is not confirmed."""
    head, override = stop_state(robot)
    if override is not None:
        print(f"softpeg robot: warning: {head} (log: {log_path})", file=sys.stderr)
        return override
    return code
