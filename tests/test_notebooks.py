"""``ugvlearn notebooks``: the py:percent tutorials as nbformat-4 notebooks."""

import json
import pathlib

import pytest

from ugvlearn import cli
from ugvlearn.plumbing import notebooks

TUTORIALS = pathlib.Path(__file__).parent.parent / "tutorials"

TEXT = """# ---
# jupyter:
#   kernelspec:
#     name: python3
# ---

# %% [markdown]
# # Title
#
# Some *math*: $x^2$.

# %%
import numpy as np

x = np.ones(3)

# %%
assert x.sum() == 3
"""


def test_cells_are_split_at_the_markers_and_markdown_is_uncommented():
    nb = notebooks.percent_to_notebook(TEXT)
    assert nb["nbformat"] == 4
    kinds = [c["cell_type"] for c in nb["cells"]]
    assert kinds == ["markdown", "code", "code"]
    assert nb["cells"][0]["source"] == ["# Title\n", "\n", "Some *math*: $x^2$."]
    assert nb["cells"][1]["source"] == ["import numpy as np\n", "\n", "x = np.ones(3)"]
    assert nb["cells"][2]["outputs"] == [] and nb["cells"][2]["execution_count"] is None


def test_every_tutorial_converts_as_jupytext_reads_it():
    """Same cells, same kinds, same text as jupytext's reading of each tutorial."""
    jupytext = pytest.importorskip("jupytext")
    paths = sorted(TUTORIALS.glob("[0-9]*.py")) + sorted(TUTORIALS.glob("solutions/[0-9]*.py"))
    assert paths
    for path in paths:
        ours = notebooks.percent_to_notebook(path.read_text())["cells"]
        theirs = [c for c in jupytext.read(path).cells if c.source.strip()]
        assert [c["cell_type"] for c in ours] == [c.cell_type for c in theirs], path.name
        for a, b in zip(ours, theirs):
            assert "".join(a["source"]).strip() == b.source.strip(), path.name


def test_the_command_writes_one_notebook_per_tutorial_and_solution(tmp_path, capsys):
    assert cli.main(["notebooks", str(tmp_path / "nb")]) == 0
    written = sorted(p.relative_to(tmp_path / "nb") for p in (tmp_path / "nb").rglob("*.ipynb"))
    want = sorted(pathlib.Path(p.relative_to(TUTORIALS)).with_suffix(".ipynb")
                  for p in list(TUTORIALS.glob("[0-9]*.py"))
                  + list(TUTORIALS.glob("solutions/[0-9]*.py")))
    assert written == want
    nb = json.loads((tmp_path / "nb" / "01_nn.ipynb").read_text())
    assert nb["cells"][0]["cell_type"] == "markdown"
    assert f"notebooks written to {tmp_path / 'nb'}" in capsys.readouterr().out


def test_a_directory_without_tutorials_is_a_clear_error(tmp_path, capsys):
    assert cli.main(["notebooks", str(tmp_path / "nb"), "--from", str(tmp_path)]) == 2
    assert "no tutorials (NN_name.py)" in capsys.readouterr().err


def test_executed_notebooks_carry_their_outputs(tmp_path):
    pytest.importorskip("nbclient")
    src = tmp_path / "src"
    src.mkdir()
    (src / "01_tiny.py").write_text(TEXT + "\n# %%\nprint(x.sum())\n")
    (path,) = notebooks.write_notebooks(str(tmp_path / "nb"), source=str(src), execute=True)
    cells = json.loads(pathlib.Path(path).read_text())["cells"]
    assert cells[-1]["outputs"][0]["text"] == ["3.0\n"]


def test_execution_shows_progress_and_each_kernel_stderr_line_once(tmp_path, capfd):
    """Every kernel writes the same warnings to its own stderr at start: they are shown once,
    under a progress bar over the notebooks."""
    pytest.importorskip("nbclient")
    src = tmp_path / "src"
    src.mkdir()
    cell = "\n# %%\nimport os\nos.write(2, b'said by every kernel\\n')\n"
    for name in ("01_a.py", "02_b.py"):
        (src / name).write_text(TEXT + cell)
    paths = notebooks.write_notebooks(str(tmp_path / "nb"), source=str(src), execute=True)
    assert len(paths) == 2
    err = capfd.readouterr().err
    assert err.count("said by every kernel") == 1
    assert "notebooks" in err and "2/2" in err
