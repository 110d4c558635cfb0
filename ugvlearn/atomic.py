"""Atomic file writes: the one helper every module that writes a result file uses.

Read :func:`write_text_atomic` (:func:`copy_file_atomic` is the same for a copy). The text
goes to a fresh temporary file in the target's folder, is flushed to the disk, and then
renamed over the target (``os.replace`` is atomic on POSIX and Windows): a reader sees the
old file or the new one, never half of one, and a crash mid-write leaves the old file intact.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile


def write_text_atomic(path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (temp file in the same folder, fsync, rename)."""
    path = os.fspath(path)
    fd, tmp = tempfile.mkstemp(suffix=".tmp", dir=os.path.dirname(os.path.abspath(path)))
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json_atomic(path, obj) -> None:
    """``obj`` as indented JSON (``indent=1``), written with :func:`write_text_atomic`."""
    write_text_atomic(path, json.dumps(obj, indent=1))


def copy_file_atomic(src, dst) -> None:
    """Copy ``src`` to ``dst`` atomically (a temp copy in ``dst``'s folder, then a rename)."""
    dst = os.fspath(dst)
    fd, tmp = tempfile.mkstemp(suffix=".tmp", dir=os.path.dirname(os.path.abspath(dst)))
    os.close(fd)
    try:
        shutil.copyfile(src, tmp)
        os.replace(tmp, dst)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
