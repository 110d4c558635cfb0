"""The scripts of `benchmarks/` still import after the library moves under them: each is
loaded as `python benchmarks/NAME.py` loads it (its folder first on the path) and must
define `main`. Running them is what `benchmarks/RESULTS.md` records; this only catches a
script left pointing at a name that moved (as `bench_probe_usage.py` was after the rules
moved to `ugvlearn/rules.py`). One script's argument parser is checked too: `eval_sets.py
--grid`, whose figures RESULTS.md cites."""

import importlib.util
import pathlib
import sys

import pytest

BENCHMARKS = pathlib.Path(__file__).resolve().parent.parent / "benchmarks"
SCRIPTS = sorted(BENCHMARKS.glob("*.py"))


def test_there_are_benchmark_scripts():
    assert len(SCRIPTS) >= 5


def load_script(script, monkeypatch):
    """``script`` imported as ``python benchmarks/NAME.py`` imports it (its folder on the path)."""
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    spec = importlib.util.spec_from_file_location(f"_bench_{script.stem}", script)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, module)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("script", SCRIPTS, ids=[s.stem for s in SCRIPTS])
def test_a_benchmark_script_imports_and_has_a_main(script, monkeypatch):
    module = load_script(script, monkeypatch)
    assert callable(getattr(module, "main", None)), f"{script.name} has no main()"


def test_eval_sets_grid_reads_speeds_and_names_bad_ones(monkeypatch):
    module = load_script(BENCHMARKS / "eval_sets.py", monkeypatch)
    assert module.speeds("3.5,4") == (3.5, 4.0)
    for bad, what in (("4,abc", "not comma-separated numbers"), ("4,-1", "finite and > 0"),
                      ("nan", "finite and > 0")):
        with pytest.raises(module.argparse.ArgumentTypeError, match=what):
            module.speeds(bad)
