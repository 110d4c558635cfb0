"""The tutorials as Jupyter notebooks (``ugvlearn notebooks DIR``), for a course to hand out.

The tutorials live in ``tutorials/`` as ``py:percent`` text files (diffable, runnable as
scripts): a line ``# %%`` starts a code cell, ``# %% [markdown]`` a markdown cell whose lines
are comments. :func:`percent_to_notebook` turns one into an nbformat-4 notebook (a dict, written
as JSON); :func:`write_notebooks` converts every tutorial and, into ``DIR/solutions``, the
exercises' solutions, and can execute them (that needs ``nbclient`` and ``ipykernel``: the
``test`` extra), with a progress bar; what the kernels print to their own stderr (the same
warnings at every kernel start) is shown once. Read :func:`percent_to_notebook` first.
"""

from __future__ import annotations

import json
import os
import pathlib
import re
import sys
import tempfile

from ugvlearn.plumbing.progress import progress_bar

CELL = re.compile(r"^# %%(.*)$")
"""A cell marker: ``# %%``, optionally followed by `` [markdown]`` or a title."""

KERNEL = {"display_name": "Python 3", "language": "python", "name": "python3"}


def _strip_header(lines: list[str]) -> list[str]:
    """Drop jupytext's YAML header (``# ---`` ... ``# ---``) at the top, if there is one."""
    if lines and lines[0].strip() == "# ---":
        for i in range(1, len(lines)):
            if lines[i].strip() == "# ---":
                return lines[i + 1:]
    return lines


def _uncomment(line: str) -> str:
    """A markdown cell's line without its comment sign (``# text`` -> ``text``)."""
    return line[2:] if line.startswith("# ") else line[1:] if line.startswith("#") else line


def _source(lines: list[str]) -> list[str]:
    """A cell's source as nbformat stores it: lines with their newlines, the last without,
    surrounding blank lines removed."""
    while lines and not lines[0].strip():
        lines = lines[1:]
    while lines and not lines[-1].strip():
        lines = lines[:-1]
    return [line + "\n" for line in lines[:-1]] + lines[-1:]


def percent_to_notebook(text: str) -> dict:
    """A ``py:percent`` file's text -> an nbformat-4 notebook (dict).

    Text before the first ``# %%`` (after the header) becomes a code cell if it is not blank.
    """
    cells, kind, body = [], "code", []

    def close():
        src = _source(body)
        if not src:
            return
        cell = {"cell_type": kind, "id": f"cell-{len(cells)}", "metadata": {}, "source": src}
        if kind == "code":
            cell.update(execution_count=None, outputs=[])
        cells.append(cell)

    for line in _strip_header(text.splitlines()):
        m = CELL.match(line)
        if m:
            close()
            kind, body = ("markdown" if "[markdown]" in m.group(1) else "code"), []
        else:
            body.append(_uncomment(line) if kind == "markdown" else line)
    close()
    return {"cells": cells, "nbformat": 4, "nbformat_minor": 5,
            "metadata": {"kernelspec": KERNEL, "language_info": {"name": "python"}}}


def tutorials_dir() -> pathlib.Path:
    """``tutorials/`` of the source tree this package was installed from (editable install)."""
    path = pathlib.Path(__file__).resolve().parents[2] / "tutorials"
    if not path.is_dir():
        raise ValueError(f"no tutorials/ beside the package ({path}): the tutorials ship with "
                         "the source tree; pass --from DIR")
    return path


def write_notebooks(out: str, source: str | None = None, execute: bool = False,
                    small: bool = False, timeout: int = 600, progress: bool = True) -> list[str]:
    """Convert ``source/NN_*.py`` (default: :func:`tutorials_dir`) to ``out/NN_*.ipynb`` and
    ``source/solutions/NN_*.py`` to ``out/solutions/NN_*.ipynb``; return the paths written.

    ``execute``: run each notebook (``nbclient``) in ``out`` so that it is handed out with its
    figures, under a progress bar (``progress``); each line the kernels write to their stderr
    is shown once. ``small`` sets ``UGVLEARN_SMALL=1`` for them (the sizes CI uses)."""
    src = pathlib.Path(source) if source else tutorials_dir()
    files = sorted(src.glob("[0-9]*.py")) + sorted((src / "solutions").glob("[0-9]*.py"))
    if not files:
        raise ValueError(f"no tutorials (NN_name.py) in {src}")
    if execute:
        try:
            import nbclient
        except ImportError:
            raise ValueError("executing notebooks needs nbclient and ipykernel: "
                             "pip install -e '.[test]'") from None
    written, shown = [], set()
    bar = progress_bar(len(files), enabled=execute and progress, desc="notebooks", unit="nb")
    try:
        for path in files:
            nb = percent_to_notebook(path.read_text())
            sub = "solutions" if path.parent.name == "solutions" else ""
            dest = pathlib.Path(out, sub, path.stem + ".ipynb")
            dest.parent.mkdir(parents=True, exist_ok=True)
            if execute:
                bar.set_postfix_str(str(pathlib.Path(sub, path.stem)))
                nb, kernel_err = _execute(nbclient, nb, dest.parent, small, timeout)
                for line in kernel_err.splitlines():
                    if line.strip() and line not in shown:     # each kernel says the same
                        shown.add(line)
                        bar.write(line, file=sys.stderr)
            tmp = dest.with_suffix(".ipynb.tmp")
            tmp.write_text(json.dumps(nb, indent=1, ensure_ascii=False) + "\n")
            os.replace(tmp, dest)
            written.append(str(dest))
            bar.update()
    finally:
        bar.close()
    return written


def _execute(nbclient, nb: dict, cwd: pathlib.Path, small: bool, timeout: int
             ) -> tuple[dict, str]:
    """Run ``nb`` in ``cwd`` with nbclient (which needs an ``nbformat`` node); return it and
    what its kernel wrote to its own stderr (not the notebook's outputs: those are in it)."""
    import nbformat

    node = nbformat.reads(json.dumps(nb), as_version=4)
    old = os.environ.get("UGVLEARN_SMALL")
    if small:
        os.environ["UGVLEARN_SMALL"] = "1"
    try:
        with tempfile.TemporaryFile("w+") as kernel_err:
            nbclient.NotebookClient(node, timeout=timeout, kernel_name="python3",
                                    resources={"metadata": {"path": str(cwd)}}
                                    ).execute(stderr=kernel_err)
            kernel_err.seek(0)
            err = kernel_err.read()
    finally:
        if small:
            if old is None:
                os.environ.pop("UGVLEARN_SMALL")
            else:
                os.environ["UGVLEARN_SMALL"] = old
    return json.loads(nbformat.writes(node)), err
