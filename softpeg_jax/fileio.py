"""Atomic file writes: readers see the old file or the whole new one, never half of it."""

from __future__ import annotations

import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np


def _read_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _read_umask()  # once, at import (os.umask is process-wide)


def _staged(path: Path, data: bytes) -> str:
    """``data`` in a temporary file beside ``path`` (flushed to disk, with the mode
    ``path`` has or ``open()`` would give it); returns the temporary's name."""
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        mode = path.stat().st_mode & 0o7777
    except OSError:
        mode = 0o666 & ~_UMASK
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        try:
            os.chmod(tmp, mode)
        except OSError:  # a file system without permissions: keep mkstemp's
            pass
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        _unlink(tmp)
        raise
    return tmp


def _unlink(tmp: str) -> None:
    try:
        os.unlink(tmp)
    except FileNotFoundError:
        pass


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` so readers see the old file or the whole new one.

    The file keeps the permissions of the one it replaces, or gets those
    ``open()`` would give a new one (0666 less the umask), not ``mkstemp``'s
    private 0600."""
    atomic_write_files({path: data})


def atomic_write_files(files: dict) -> None:
    """Write several files ({path: bytes}) so that none is replaced before all are written.

    Every file is first written in full to a temporary beside it; only then are
    they renamed over the old ones, in the dict's order. A failure while writing
    (a full disk, a path that is a folder, Ctrl-C) leaves every old file as it
    was and no temporary behind; each file is always the old or the whole new one.
    (The renames are in the folders the temporaries were made in; a Ctrl-C
    between two of them can still leave the first files new.)
    """
    for path in files:  # os.replace onto a folder fails only at the rename: refuse it before
        if Path(path).is_dir():
            raise IsADirectoryError(f"{path} is a folder, not a file: nothing written")
    staged: list[tuple[str, Path]] = []
    try:
        for path, data in files.items():
            path = Path(path)
            staged.append((_staged(path, data), path))
        while staged:
            tmp, path = staged[0]
            os.replace(tmp, path)
            staged.pop(0)
    except BaseException:
        for tmp, _ in staged:
            _unlink(tmp)
        raise


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, default=jsonable) + "\n").encode())


def atomic_save_npz(path: str | os.PathLike, **arrays: Any) -> None:
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    atomic_write_bytes(path, buf.getvalue())


def jsonable(x: Any) -> Any:
    """``json.dumps``' ``default``: numpy arrays and scalars as JSON values, anything else as its str."""
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if hasattr(x, "tolist"):
        return x.tolist()
    return str(x)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode())
