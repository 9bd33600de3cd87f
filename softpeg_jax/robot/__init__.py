"""Thin real-robot adapter: one interface, three backends, a safety layer.

- :mod:`.interface`  the :class:`RobotInterface` protocol, :class:`Pose`, errors
- :mod:`.safety`     :class:`SafeRobot` (clamps, workspace box, watchdog, stop-on-exit)
- :mod:`.runlog`     JSON-lines run log and atomic file writes
- :mod:`.sim`        MJX model behind the interface
- :mod:`.kinematic`  tiny numpy first-order arm (test double, fixture arm)
- :mod:`.rosbridge`  roslibpy backend (mocap PoseStamped in, Twist out, SetBool wrist)
- :mod:`.replay`     plays a logged run back
- :mod:`.skills`     skill runner: approach -> contact -> fit -> align -> insertion
- :mod:`.learn`      PILCO on the robot, one trial at a time, resumable
- :mod:`.runinfo`    what a policy folder holds (rate, horizons, variants) and its policies
- :mod:`.cli`        ``softpeg robot run|learn``

Importing this package stays light (no jax); heavy modules import jax themselves.
"""
