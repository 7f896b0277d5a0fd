"""The wheel: built from the sources, installed outside the checkout, usable from an empty folder.

The wheel is built from a copy of the packaged files (nothing is written into the checkout), then
installed without dependencies into a fresh virtual environment whose only link to the test
environment is one ``.pth`` line naming the test environment's site-packages, for numpy, torch,
highway-env and the rest (so the test takes seconds and no network). The commands then run from an
empty folder with no ``PYTHONPATH``: the profiles, the default model and the paper's values can
only come from inside the installed packages.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

import scps
from scps.profiles import shipped_profiles

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("scps", "record", "analyze", "replay")
#: files the code reads at run time, as the wheel must hold them
SHIPPED = ("scps/data/profiles/cautious.toml", "scps/data/profiles/efficient.toml",
           "record/data/models/highway_dqn/model.zip", "analyze/data/paper_results.csv")


def _run(args: list[str], cwd: Path, env: dict[str, str], timeout: float = 300) -> str:
    result = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True,
                            timeout=timeout)
    assert result.returncode == 0, f"{args} failed:\n{result.stdout}\n{result.stderr}"
    return result.stdout


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A wheel built (without build isolation) from a copy of the packaged sources."""
    source = tmp_path_factory.mktemp("source")
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy2(ROOT / name, source / name)
    for package in PACKAGES:
        shutil.copytree(ROOT / package, source / package,
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "checkpoints"))
    before = set(source.rglob("*"))
    out = tmp_path_factory.mktemp("dist")
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
          "--quiet", "--wheel-dir", str(out), str(source)], cwd=out, env=dict(os.environ))
    (built,) = out.glob("scps-*.whl")
    left = sorted({p.relative_to(source).parts[0] for p in set(source.rglob("*")) - before})
    _check_build_leftovers(left)
    for name in left:  # clean what the build left where it ran, as README says
        shutil.rmtree(source / name)
    return built


def _check_build_leftovers(left: list[str]) -> None:
    """What ``pip wheel .`` leaves in the folder it builds in (setuptools' ``build/`` and
    ``*.egg-info``) is what README says and what .gitignore ignores."""
    assert "build" in left, left
    assert all(name == "build" or name.endswith(".egg-info") for name in left), left
    ignored = (ROOT / ".gitignore").read_text().splitlines()
    assert "build/" in ignored and "*.egg-info/" in ignored
    assert "leaves `build/`" in (ROOT / "README.md").read_text()


def test_wheel_holds_the_data_licence_and_version(wheel: Path) -> None:
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
        info = f"scps-{scps.__version__}.dist-info"
        metadata = archive.read(f"{info}/METADATA").decode()
    assert set(SHIPPED) <= names, sorted(set(SHIPPED) - names)
    assert {f"scps/data/profiles/{name}.toml" for name in shipped_profiles()} <= names
    assert f"{info}/licenses/LICENSE" in names
    assert f"Version: {scps.__version__}\n" in metadata
    assert "License-Expression: MIT\n" in metadata
    assert not any(name.startswith(("tests/", "results/", "benchmarks/")) for name in names)


@pytest.fixture(scope="module")
def installed(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, str]]:
    """A fresh venv outside the checkout with the wheel installed; (its bin folder, environment)."""
    venv = tmp_path_factory.mktemp("venv")
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True,
                   timeout=120)
    python = venv / "bin" / "python"
    site = Path(_run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                     cwd=venv, env={}).strip())
    (site / "test-environment.pth").write_text(sysconfig.get_path("purelib") + "\n")
    env = {"PATH": f"{venv / 'bin'}{os.pathsep}{os.environ.get('PATH', '')}",
           "HOME": str(venv), "MPLBACKEND": "Agg"}
    _run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps",
          "--no-index", "--quiet", str(wheel)], cwd=venv, env={**os.environ, **env})
    return venv / "bin", env


def test_installed_wheel_records_analyses_and_replays_from_an_empty_folder(
        installed: tuple[Path, dict[str, str]], tmp_path: Path) -> None:
    bin_dir, env = installed
    work = tmp_path / "empty"
    work.mkdir()
    where = _run([str(bin_dir / "python"), "-c",
                  "import importlib.metadata as m, scps, record.runner.config as c, analyze.paper as p;"
                  "print(scps.__file__, c.DEFAULT_MODEL, p.PAPER_RESULTS, m.version('scps'))"],
                 cwd=work, env=env).split()
    venv = bin_dir.parent
    assert all(Path(path).is_relative_to(venv) for path in where[:3]), where
    assert where[3] == scps.__version__
    assert _run([str(bin_dir / "scps"), "--version"], cwd=work, env=env).strip() \
        == f"scps {scps.__version__}"

    _run([str(bin_dir / "scps"), "record", "--episodes", "1"], cwd=work, env=env, timeout=600)
    (log,) = (work / "runs" / "record").glob("*/exp0.mcap")
    report = _run([str(bin_dir / "scps"), "analyze", "--json", "report.json", "--paper"], cwd=work,
                  env=env)
    assert "adaptive" in report.lower()
    (config,) = json.loads((work / "report.json").read_text())["configurations"]
    assert config["episodes"] == 1 and config["method"] == "adaptive"
    _run([str(bin_dir / "scps"), "replay", str(log), "--save", "out.rrd"], cwd=work, env=env)
    assert (work / "out.rrd").stat().st_size > 0
    model_path, commit = _run([str(bin_dir / "python"), "-c",
                               "import sys; from record.logs.logread import read_log;"
                               "m = read_log(sys.argv[1]).metadata;"
                               "print(m['model_path'], m['git_commit'])", str(log)],
                              cwd=work, env=env).split()
    assert Path(model_path).is_relative_to(venv)
    assert commit == "unknown"  # not run from a checkout
