"""The ``scps`` command: help for every subcommand, profiles listing and checking."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import pytest

from scps.cli import SUBCOMMANDS
from scps.errors import FieldError, ScpsError
from scps.profiles import PROFILES_DIR


def scps(*args: str) -> subprocess.CompletedProcess[str]:
    """Run ``scps ARGS`` in a subprocess."""
    return subprocess.run([sys.executable, "-m", "scps.cli", *args], capture_output=True,
                          text=True, timeout=120)


def test_help_lists_every_subcommand() -> None:
    result = scps("--help")
    assert result.returncode == 0
    for name in SUBCOMMANDS:
        assert name in result.stdout
    assert {"profiles", "train", "record", "verify"} <= set(SUBCOMMANDS)


@pytest.mark.parametrize("name", sorted(SUBCOMMANDS))
def test_each_subcommand_has_help(name: str) -> None:
    result = scps(name, "--help")
    assert result.returncode == 0 and f"usage: scps {name}" in result.stdout


def test_profiles_lists_the_shipped_thresholds() -> None:
    result = scps("profiles")
    assert result.returncode == 0
    lines = {line.split()[0]: line.split() for line in result.stdout.splitlines()[1:]}
    assert lines["cautious"][1:6] == ["25.0", "15.0", "3.0", "1.0", "right"]
    assert lines["efficient"][1:6] == ["30.0", "10.0", "2.0", "1.0", "left"]


def test_profiles_check(tmp_path: Path) -> None:
    good = scps("profiles", "check", str(PROFILES_DIR / "cautious.toml"))
    assert good.returncode == 0 and "valid profile" in good.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[norms]\nspeed_limit_mps = 25.0\nfollowing_distance_m = 15.0\n'
                   'min_ttc_s = 3.0\nlane_preference = "up"\n')
    result = scps("profiles", "check", str(bad))
    assert result.returncode == 2
    assert str(bad) in result.stderr and "lane_preference" in result.stderr and "up" in result.stderr
    assert "Traceback" not in result.stderr
    assert scps("profiles", "check").returncode == 2


def test_analyze_defaults_to_the_record_output(tmp_path: Path, recorded_log: Path) -> None:
    import shutil

    def analyze() -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "scps.cli", "analyze"], capture_output=True,
                              text=True, timeout=300, cwd=tmp_path)

    missing = analyze()
    assert missing.returncode == 2 and "runs/record" in missing.stderr
    target = tmp_path / "runs" / "record" / "cfg" / "exp0.mcap"
    target.parent.mkdir(parents=True)
    shutil.copy(recorded_log, target)
    found = analyze()
    assert found.returncode == 0, found.stderr
    assert "adaptive" in found.stdout


def test_field_errors_are_reported_under_their_flags() -> None:
    from scps.cli import build_parser
    from scps.errors import FieldError

    error = FieldError("base_seed", ": {deltas} and {method} disagree", refs=("deltas", "method"))
    assert str(error) == "base_seed: deltas and method disagree"
    assert FieldError("episodes", "must be > 0").renamed({"episodes": "--episodes"}) \
        == "--episodes must be > 0"
    (action,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    parsers: dict[str, argparse.ArgumentParser] = action.choices
    record = parsers["record"].get_default("_flags")
    assert record["base_seed"] == "--seed" and record["episodes"] == "--episodes"
    assert error.renamed(parsers["replay"].get_default("_flags")) \
        == "base_seed: --sweep and --method disagree"
    assert parsers["train"].get_default("_flags")["n_envs"] == "--n-envs"


def _failing(error: BaseException) -> object:
    def run(args: argparse.Namespace) -> int:
        raise error
    return run


@pytest.mark.parametrize("error", [ValueError("an internal check\nfailed"), TypeError("bad call"),
                                   KeyError("x"), ZeroDivisionError()])
def test_an_error_that_is_not_bad_input_is_reported_as_a_bug(
        error: BaseException, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    """Only ScpsError (bad input) and OSError exit 2; anything else is a bug of scps: one line
    saying so and how to see the traceback, exit 70 (a plain ValueError too)."""
    import record.cli.verify
    from scps import cli

    monkeypatch.setattr(record.cli.verify, "run", _failing(error))
    assert cli.main(["verify", "x.mcap"]) == cli.EXIT_BUG == 70
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith("scps verify: internal error (a bug in scps, please report it): "
                               f"{type(error).__name__}")
    assert lines[0].endswith("run again with SCPS_DEBUG=1 for the traceback")
    monkeypatch.setenv("SCPS_DEBUG", "1")
    with pytest.raises(type(error)):
        cli.main(["verify", "x.mcap"])


@pytest.mark.parametrize("error", [ScpsError("no such log"), FieldError("episodes", "must be >= 1"),
                                   PermissionError("cannot write out/")])
def test_bad_input_and_os_errors_exit_2(error: BaseException, monkeypatch: pytest.MonkeyPatch,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    import record.cli.verify
    from scps import cli

    monkeypatch.setattr(record.cli.verify, "run", _failing(error))
    assert cli.main(["verify", "x.mcap"]) == cli.EXIT_USAGE == 2
    assert capsys.readouterr().err == f"scps verify: error: {error}\n"


def test_a_bug_exits_70_from_the_command() -> None:
    """The exit code as a shell sees it, from a real process."""
    code = ("import sys, record.cli.verify as v, scps.cli as c\n"
            "def run(args): raise AttributeError('no such attribute')\n"
            "v.run = run\nsys.exit(c.main(['verify', 'x.mcap']))\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 70
    assert result.stderr == ("scps verify: internal error (a bug in scps, please report it): "
                             "AttributeError: no such attribute; run again with SCPS_DEBUG=1 "
                             "for the traceback\n")
