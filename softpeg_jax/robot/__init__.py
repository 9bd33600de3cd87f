"""Thin real-robot adapter: one interface, three backends, a safety layer.

- :mod:`.interface`  the :class:`RobotInterface` protocol, :class:`Pose`, errors
- :mod:`.safety`     :class:`SafeRobot` (clamps, workspace box, watchdog, stop-on-exit)
- :mod:`.safety_limits`  :class:`SafetyConfig`, the limits :class:`SafeRobot` enforces
- :mod:`.runlog`     JSON-lines run log
- :mod:`.sim`        MJX model behind the interface
- :mod:`.kinematic`  tiny numpy first-order arm (test double, fixture arm)
- :mod:`.rosbridge`  roslibpy backend (mocap PoseStamped in, Twist out, SetBool wrist)
- :mod:`.replay`     plays a logged run back
- :mod:`.bringup`    ``softpeg robot check``: stream, axis and surface checks, the calibration file
- :mod:`.skills`     skill graph runner: approach -> contact -> fit -> align -> insertion
- :mod:`.rollout`    one learned primitive's fixed-rate rollout; skill config, observer, results
- :mod:`.moves`      the pre-designed approach, contact and recovery moves
- :mod:`.learn`      PILCO on the robot, one trial at a time, resumable
- :mod:`.runinfo`    what a policy folder holds (rate, horizons, variants)
- :mod:`.policies`   a policy folder's policies, restored and compiled
- :mod:`.cli`        ``softpeg robot check|run|learn``: the parser and the dispatch
- :mod:`.cli_args`   the flags and the policy folder, checked before connecting
- :mod:`.cli_run`, :mod:`.cli_learn`, :mod:`.cli_check`  one module per subcommand
- :mod:`.cli_outcome`  how a command ended: the stop report and the exit code

Importing this package stays light (no jax); heavy modules import jax themselves.
"""
