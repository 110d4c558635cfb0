"""The ``ugvlearn`` command: help, version, and one-line errors with exit status 2."""

import subprocess
import sys

import pytest

from ugvlearn import __version__, cli


def test_help_lists_every_subcommand(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for cmd in ("demo", "train", "evaluate", "simrover", "drive"):
        assert cmd in out


def test_version(capsys):
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == __version__


def test_user_errors_are_one_line_and_exit_2(tmp_path, capsys):
    assert cli.main(["evaluate", str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert cli.main(["train", "--set", "no_such_field=1", "--no-eval"]) == 2
    assert "has no field 'no_such_field'" in capsys.readouterr().err


def test_python_dash_m_is_the_same_command():
    r = subprocess.run([sys.executable, "-m", "ugvlearn", "--help"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and "simrover" in r.stdout
