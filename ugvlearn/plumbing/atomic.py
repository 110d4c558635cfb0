"""Atomic file writes: the one helper every module that writes a result file uses, and the
``.npz`` files of arrays (networks, optimiser state, replay) written with it.

Read :func:`_write_atomically`: the content goes to a fresh temporary file in the target's
folder, is flushed to the disk, and then renamed over the target (``os.replace`` is atomic
on POSIX and Windows): a reader sees the old file or the new one, never half of one, and a
crash mid-write leaves the old file intact. :func:`write_text_atomic`,
:func:`write_json_atomic`, :func:`copy_file_atomic` and :func:`save_npz` write through it;
:func:`load_npz` reads an ``.npz`` back (``allow_pickle=False``).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import zipfile

import numpy as np


def _write_atomically(path, write_fn, mode: str) -> None:
    """Open a temporary file next to ``path`` in ``mode`` ("w" or "wb"), call
    ``write_fn(file)``, flush and fsync it, then rename it over ``path``. On any error the
    temporary file is removed and ``path`` is left as it was."""
    path = os.fspath(path)
    fd, tmp = tempfile.mkstemp(suffix=".tmp", dir=os.path.dirname(os.path.abspath(path)))
    try:
        with os.fdopen(fd, mode) as f:
            write_fn(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_text_atomic(path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (temp file in the same folder, fsync, rename)."""
    _write_atomically(path, lambda f: f.write(text), "w")


def write_json_atomic(path, obj) -> None:
    """``obj`` as indented JSON (``indent=1``), written with :func:`write_text_atomic`."""
    write_text_atomic(path, json.dumps(obj, indent=1))


def copy_file_atomic(src, dst) -> None:
    """Copy ``src`` to ``dst`` atomically (a temp copy in ``dst``'s folder, then a rename)."""
    def copy(f):
        with open(src, "rb") as s:
            shutil.copyfileobj(s, f)

    _write_atomically(dst, copy, "wb")


def save_npz(path, arrays: dict) -> None:
    """Write a dict of arrays to ``path`` (.npz, uncompressed) atomically: a crash mid-write
    leaves any previous file at ``path`` intact."""
    _write_atomically(path, lambda f: np.savez(f, **{k: np.asarray(v)
                                                     for k, v in arrays.items()}), "wb")


def load_npz(path) -> dict:
    """The dict of arrays in ``path`` (``allow_pickle=False``); a missing, truncated or
    foreign file is a ``ValueError`` naming it."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise ValueError(f"cannot load '{path}': no such file")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        # numpy's own message may suggest allow_pickle=True: never pass that on to a user
        raise ValueError(f"cannot load '{path}': not a readable .npz archive") from e
