"""Run logs (JSON lines).

Every robot run writes ``<dir>/robot_log.jsonl``: one JSON object per line,
``{"t": backend time, "wall": unix time, "kind": "tick"|"event", ...}``; a tick
has ``pose`` [t, y, z, alpha] and ``cmd`` [ydot, zdot] (the command actually
sent, after the safety clamps) and, when asked for, ``cmd_raw`` (before them);
an event has ``event`` (a name) and free-form fields.

Each line is written with a single ``os.write`` on an ``O_APPEND`` descriptor,
so the file only ever grows by whole lines; the descriptor is fsynced at close.
(Rewriting the whole log through a temporary file at 5 Hz would also be atomic
but would lose everything since the last rewrite on a crash; the append keeps
every line up to the crash.) Trial data and summaries, which must never be
half-written, go through :mod:`softpeg_jax.fileio` (temp file + ``os.replace``).
"""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

from softpeg_jax.fileio import jsonable


class RunLog:
    """Append-only JSON-lines log. Thread-safe (the watchdog thread logs too)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        self._lock = threading.Lock()

    def write(self, record: dict) -> None:
        record = {"wall": time.time(), **record}
        line = (json.dumps(record, default=jsonable, allow_nan=True) + "\n").encode()
        with self._lock:
            if self._fd is None:
                raise ValueError(f"run log {self.path} is closed")
            os.write(self._fd, line)

    def tick(self, t: float, pose, cmd, **extra) -> None:
        self.write({"t": t, "kind": "tick", "pose": None if pose is None else pose.to_json(),
                    "cmd": [float(c) for c in cmd], **extra})

    def event(self, t: float, name: str, **fields) -> None:
        self.write({"t": t, "kind": "event", "event": name, **fields})

    def close(self) -> None:
        with self._lock:
            if self._fd is not None:
                os.fsync(self._fd)
                os.close(self._fd)
                self._fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_log(path: str | os.PathLike) -> list[dict]:
    """Parse a run log; a malformed line is an error naming the file and line."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no run log at {path}")
    records = []
    with open(path, "rb") as f:
        for i, raw in enumerate(f, start=1):
            if not raw.endswith(b"\n"):
                raise ValueError(f"{path}:{i}: truncated last line (the run was killed mid-write)")
            try:
                records.append(json.loads(raw))
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}:{i}: not a JSON log line ({e})") from None
    return records
