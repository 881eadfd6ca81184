"""Crash-safe file replacement: a reader sees the old file or the new one, never a torn one. The
one implementation: the config store's overrides, calibrated site files, eval reports and a
recording's meta.json all go through it."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path


def atomic_write(path: str | os.PathLike[str], data: bytes, mode: int | None = 0o640, *,
                 temp_name: str | None = None) -> None:
    """Write ``data`` to a temp file beside ``path``, fsync it, rename it over ``path`` and fsync
    the folder so the rename itself survives a power cut.

    ``mode``: the file's permissions (None: what the process umask gives a new file).
    ``temp_name``: a fixed name for the temp file in the same folder (a format that documents its
    temp file, like a recording's ``meta.json.tmp``); by default a unique hidden name."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    if temp_name is None:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    else:
        tmp = str(target.parent / temp_name)
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        if mode is not None:
            os.chmod(tmp, mode)
        os.replace(tmp, target)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    dir_fd = os.open(target.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def atomic_write_text(path: str | os.PathLike[str], text: str, mode: int | None = 0o640, *,
                      temp_name: str | None = None) -> None:
    atomic_write(path, text.encode("utf-8"), mode, temp_name=temp_name)
