"""Every tutorial in tutorials/ runs top to bottom as a notebook (small sizes).

Tutorials are jupytext ``py:percent`` files; here each is converted to a notebook and executed
by nbclient with ``UGVLEARN_SMALL=1`` so that it finishes in well under two minutes. The
exercises' solutions (``tutorials/solutions/NN_name.py``, apart from the tutorials so that a
course can hand the tutorials out alone) run the same way: each checks its answers. And each
exercise has its solution: a section ``## N`` of the solutions file whose code asserts (so
running it checks the answer), and each tutorial says what its exercises test ("What you
should now be able to do", each item naming its exercises).
"""

import ast
import os
import pathlib
import re

import pytest

from ugvlearn.plumbing.notebooks import percent_to_notebook

ROOT = pathlib.Path(__file__).parent.parent / "tutorials"
TUTORIALS = sorted(ROOT.glob("[0-9]*.py"))
NOTEBOOKS = TUTORIALS + sorted((ROOT / "solutions").glob("[0-9]*.py"))
PLAIN_ONLY = ("02_sac",)
"""Tutorials that step through the plain code and must never execute a speed-up: at their end,
no module of ``ugvlearn.fast`` has been imported. (Matched by stem, so their solutions too.)"""
NO_SPEED_UP = ("import sys\n"
               "fast = sorted(m for m in sys.modules if m.startswith('ugvlearn.fast'))\n"
               "assert not fast, f'speed-up code ran: {fast}'")


def test_there_are_tutorials():
    assert TUTORIALS, "tutorials/ holds no NN_name.py tutorial"


@pytest.mark.parametrize("path", NOTEBOOKS,
                         ids=[p.stem + ("-solutions" if p.parent.name == "solutions" else "")
                              for p in NOTEBOOKS])
def test_tutorial_runs(path, monkeypatch, tmp_path):
    jupytext = pytest.importorskip("jupytext")
    nbclient = pytest.importorskip("nbclient")
    monkeypatch.setenv("UGVLEARN_SMALL", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = jupytext.read(path)
    if path.stem in PLAIN_ONLY:
        nb.cells.append(jupytext.reads(NO_SPEED_UP, fmt="py:percent").cells[0])
    client = nbclient.NotebookClient(nb, timeout=120, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    assert not errors
    assert os.environ["UGVLEARN_SMALL"] == "1"


def _cells(path):
    """(kind, text) of each cell of a py:percent file, markdown uncommented."""
    return [(c["cell_type"], "".join(c["source"]))
            for c in percent_to_notebook(path.read_text())["cells"]]


def _section(path, heading: str) -> list[str]:
    """The lines of the markdown under ``## heading`` up to the next ``## `` heading."""
    lines, inside = [], False
    for kind, text in _cells(path):
        if kind != "markdown":
            continue
        for line in text.splitlines():
            if line.startswith("## "):
                inside = line[3:].strip() == heading
            elif inside:
                lines.append(line)
    return lines


def exercise_numbers(path) -> list[int]:
    """The numbers of the list ``1. ...``, ``2. ...`` under the tutorial's ``## Exercises``."""
    return [int(m.group(1)) for line in _section(path, "Exercises")
            if (m := re.match(r"(\d+)\. ", line))]


def asserts_by_section(path) -> dict[int, int]:
    """Solution section ``## N ...`` -> how many checks its code cells make (``assert``
    statements and ``assert_*`` calls such as ``np.testing.assert_allclose``)."""
    checks, current = {}, None
    for kind, text in _cells(path):
        if kind == "markdown":
            for line in text.splitlines():
                if m := re.match(r"## (\d+)\b", line):
                    current = int(m.group(1))
                    checks.setdefault(current, 0)
        elif current is not None:
            for node in ast.walk(ast.parse(text)):
                name = getattr(getattr(node, "func", None), "attr", None) or getattr(
                    getattr(node, "func", None), "id", "")
                checks[current] += isinstance(node, ast.Assert) or (
                    isinstance(node, ast.Call) and name.startswith("assert_"))
    return checks


def test_the_parsers_see_what_a_student_sees(tmp_path):
    """The checks below read the files as these helpers do; on a made-up pair they find an
    exercise without a solution and a solution that checks nothing."""
    tut, sol = tmp_path / "01_x.py", tmp_path / "01_x_sol.py"
    tut.write_text("# %% [markdown]\n# ## Exercises\n#\n# 1. One.\n#    more\n# 2. Two.\n"
                   "# 3. Three.\n#\n# ## After\n#\n# 4. Not an exercise.\n")
    sol.write_text("# %%\nimport numpy as np\n\n# %% [markdown]\n# ## 1. One\n\n# %%\n"
                   "assert 1 + 1 == 2\n\n# %% [markdown]\n# ## 2 · Two\n\n# %%\nprint(2)\n"
                   "\n# %% [markdown]\n# ## 4. Four\n\n# %%\nnp.testing.assert_allclose(1, 1)\n")
    assert exercise_numbers(tut) == [1, 2, 3]
    assert asserts_by_section(sol) == {1: 1, 2: 0, 4: 1}


@pytest.mark.parametrize("path", TUTORIALS, ids=[p.stem for p in TUTORIALS])
def test_every_exercise_has_a_solution_that_checks_its_answer(path):
    numbers = exercise_numbers(path)
    assert numbers == list(range(1, len(numbers) + 1)) and numbers, \
        f"{path.name}: its Exercises list is not numbered 1..n"
    solution = ROOT / "solutions" / path.name
    assert solution.exists(), f"{path.name} has exercises but no solutions/{path.name}"
    checks = asserts_by_section(solution)
    assert sorted(checks) == numbers, \
        f"solutions/{path.name}: sections {sorted(checks)} for exercises {numbers}"
    unchecked = [n for n, k in checks.items() if k == 0]
    assert not unchecked, f"solutions/{path.name}: exercises {unchecked} assert nothing"


@pytest.mark.parametrize("path", TUTORIALS, ids=[p.stem for p in TUTORIALS])
def test_what_a_student_can_do_is_what_the_exercises_test(path):
    """Each item of the list names the exercises that test it; each exercise tests one."""
    items = "\n".join(_section(path, "What you should now be able to do")).split("\n* ")
    items = [i for i in items if i.strip()]
    assert items, f"{path.name}: no 'What you should now be able to do' list"
    named = []
    for item in items:
        cited = re.search(r"\(exercises? ([\d, and]+)\)", item)
        assert cited, f"{path.name}: the item {item.strip()[:60]!r} names no exercise"
        named += [int(n) for n in re.findall(r"\d+", cited.group(1))]
    assert sorted(set(named)) == exercise_numbers(path), \
        f"{path.name}: the list names exercises {sorted(set(named))}"
