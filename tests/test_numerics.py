"""Portable numerics (scps/numerics.py): the environment it sets, the fingerprint, and recordings
at two dispatch levels that are byte-identical in portable mode and differ without it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from record.logs.logread import read_log
from scps import numerics
from scps.cli import _portable_off


def test_portable_variables_disable_every_dispatch_target_and_keep_the_users() -> None:
    targets = numerics.dispatch_targets()
    assert targets and "X86_V2" not in targets  # the baseline is never a dispatch target
    values = numerics.portable_variables({"NPY_DISABLE_CPU_FEATURES": "AVX512_ICL  X86_V4",
                                          "GLIBC_TUNABLES": "glibc.malloc.check=3"})
    words = values["NPY_DISABLE_CPU_FEATURES"].split()
    assert words[:2] == ["AVX512_ICL", "X86_V4"] and set(words) == set(targets)
    assert len(words) == len(set(words))
    assert values["GLIBC_TUNABLES"] == ("glibc.malloc.check=3:glibc.cpu.hwcaps="
                                        + ",".join(numerics.GLIBC_HIDDEN))
    assert {k: values[k] for k in numerics.PINNED} == numerics.PINNED


def test_glibc_hwcaps_already_set_are_extended_not_duplicated() -> None:
    tunables = numerics.portable_variables(
        {"GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX512F,-FMA:glibc.malloc.check=3"})["GLIBC_TUNABLES"]
    hwcaps, malloc = tunables.split(":")
    assert malloc == "glibc.malloc.check=3"
    caps = hwcaps.removeprefix("glibc.cpu.hwcaps=").split(",")
    assert caps[:2] == ["-AVX512F", "-FMA"] and set(caps) == {"-AVX512F", *numerics.GLIBC_HIDDEN}
    assert len(caps) == len(set(caps))


def test_portable_values_are_a_fixed_point() -> None:
    once = numerics.portable_variables({})
    assert numerics.portable_variables(once) == once
    assert numerics._is_portable(once) and not numerics._is_portable({})
    assert not numerics._is_portable({**once, "OPENBLAS_CORETYPE": "Haswell"})


@pytest.mark.parametrize(("value", "on"), [("", True), ("1", True), ("0", False),
                                           ("off", False), (" False ", False), ("no", False)])
def test_scps_portable_variable(value: str, on: bool) -> None:
    assert numerics.requested({"SCPS_PORTABLE": value}) is on


def test_no_portable_flag_counts_only_before_the_subcommand() -> None:
    assert _portable_off(["--no-portable", "record", "--episodes", "1"])
    assert not _portable_off(["record", "--no-portable"])  # argparse refuses it there
    assert not _portable_off(["record"]) and not _portable_off([])


def test_identity_ignores_the_cpu_only_in_portable_mode() -> None:
    base = {"portable": "true", "numpy": "2.4.6", "numpy_baseline": "X86_V2",
            "libc": "glibc 2.36", "machine": "x86_64", "simd_enabled": "",
            "openblas_core": "Nehalem", "cpu_model": "AMD EPYC", "platform": "Linux-a"}
    other_cpu = {**base, "cpu_model": "Intel Xeon", "platform": "Linux-b"}
    assert numerics.differences(base, other_cpu) == []
    host = {**base, "portable": "false", "simd_enabled": "X86_V3 X86_V4"}
    assert numerics.differences(host, {**host, "cpu_model": "Intel Xeon"}) == [
        "cpu_model 'AMD EPYC' vs 'Intel Xeon'"]
    assert "portable 'false' vs 'true'" in numerics.differences(host, base)
    assert numerics.differences({}, base) == ["fingerprint missing in one of them"]
    assert numerics.differences({}, {}) == []


def test_fingerprint_round_trips_and_garbage_decodes_to_nothing() -> None:
    fingerprint = numerics.fingerprint()
    assert numerics.decode(numerics.encode(fingerprint)) == fingerprint
    assert set(fingerprint) >= {"portable", "numpy", "simd_found", "simd_enabled", "cpu_model",
                                "libc", "platform"}
    assert numerics.decode("not json") == {} and numerics.decode("[1]") == {}
    assert numerics.decode(None) == {}


def test_this_session_runs_portable_unless_opted_out() -> None:
    """conftest.py starts the session again in portable numerics: this test fails if it did not."""
    if not numerics.requested():
        pytest.skip("SCPS_PORTABLE=0")
    assert numerics.in_effect(), numerics.describe(numerics.fingerprint())
    assert numerics.enabled_targets() == []
    assert numerics.fingerprint()["portable"] == "true"


# ------------------------------------------------------------------------------ two dispatch levels
#: an x86-64-v2 CPU as this one can play it: no numpy SIMD target, libm without FMA, OpenBLAS v2
EMULATED_V2 = {"NPY_DISABLE_CPU_FEATURES": " ".join(numerics.dispatch_targets()),
               "GLIBC_TUNABLES": "glibc.cpu.hwcaps=-FMA,-FMA4", "OPENBLAS_CORETYPE": "Nehalem"}


def _record(out: Path, *, portable: bool, extra: dict[str, str], workers: int) -> dict[str, str]:
    """``scps record`` in a fresh process started with ``extra`` on top of a clean environment."""
    env = {k: v for k, v in os.environ.items()
           if k not in (*numerics.VARIABLES, numerics.REEXEC_VAR, numerics.PORTABLE_VAR)}
    env.update(extra)
    env[numerics.PORTABLE_VAR] = "1" if portable else "0"
    subprocess.run([sys.executable, "-m", "scps.cli", "record", "--episodes", "2", "--seed", "5",
                    "--workers", str(workers), "--sim", "batch", "--no-progress", "--out", str(out)],
                   env=env, check=True, capture_output=True, timeout=600)
    return numerics.decode(read_log(out).metadata["numerics"])


def _steps(path: Path) -> list[bytes]:
    from mcap.reader import NonSeekingReader

    from record.logs import schema

    with path.open("rb") as handle:
        return [m.data for _, c, m in NonSeekingReader(handle).iter_messages(log_time_order=False)
                if c.topic == schema.STEP_TOPIC]


def test_two_dispatch_levels_give_identical_logs_only_in_portable_mode(tmp_path: Path) -> None:
    """The host's own dispatch and an emulated x86-64-v2 host: the step messages differ without
    portable mode and are byte-identical with it (in the main process and in pool workers,
    started from an emulated AVX2 host too); each log's fingerprint says which it was."""
    host = _record(tmp_path / "host.mcap", portable=False, extra={}, workers=1)
    if not host["simd_found"] and "fma" not in Path("/proc/cpuinfo").read_text():
        pytest.skip("this CPU has nothing above x86-64-v2 to compare with")
    v2 = _record(tmp_path / "v2.mcap", portable=False, extra=EMULATED_V2, workers=1)
    assert host["portable"] == v2["portable"] == "false"
    assert v2["simd_enabled"] == "" and host["simd_enabled"] == host["simd_found"]
    assert _steps(tmp_path / "host.mcap") != _steps(tmp_path / "v2.mcap"), \
        "the two dispatch levels no longer differ: this test shows nothing about portable mode"

    a = _record(tmp_path / "a.mcap", portable=True, extra={}, workers=1)
    avx2 = {"NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL"}
    b = _record(tmp_path / "b.mcap", portable=True, extra=avx2, workers=2)
    assert a["portable"] == b["portable"] == "true" and a["simd_enabled"] == b["simd_enabled"] == ""
    assert json.loads(b["environment"])["NPY_DISABLE_CPU_FEATURES"].startswith("X86_V4 AVX512_ICL")
    assert _steps(tmp_path / "a.mcap") == _steps(tmp_path / "b.mcap")
    assert _steps(tmp_path / "a.mcap") != _steps(tmp_path / "host.mcap")

    # going on with the non-portable output in portable mode: refused in one line, not mixed
    env = {**os.environ, numerics.PORTABLE_VAR: "1"}
    again = subprocess.run([sys.executable, "-m", "scps.cli", "record", "--episodes", "2",
                            "--seed", "5", "--workers", "1", "--no-progress", "--out",
                            str(tmp_path / "host.mcap")], env=env, capture_output=True, text=True,
                           timeout=600)
    assert again.returncode == 2, again.stderr
    assert again.stderr.count("\n") == 1 and "recorded under other numerics" in again.stderr


FIXTURE = Path(__file__).resolve().parent / "fixtures" / "in-distribution_adaptive_cautious_3ep.mcap"


def _copy_with(out: Path, **changes: str) -> Path:
    """The fixture written again as another experiment, with metadata ``changes``."""
    from record.logs.logfile import LogWriter
    from record.logs.logread import episode_records
    from record.logs.metadata import DIGEST_KEY, digest

    changed = {**read_log(FIXTURE).metadata, "experiment": "1", **changes}
    changed[DIGEST_KEY] = digest(changed)  # the writer keeps the record's schema_version
    changed.pop("schema_version")
    with LogWriter(out, changed, view=False) as log:
        for record in episode_records(FIXTURE):
            log.write_episode(record)
        log.mark_complete()
    return out


def test_analyze_notes_logs_of_different_fingerprints(tmp_path: Path) -> None:
    from analyze.load import read_runs

    fingerprint = numerics.decode(read_log(FIXTURE).metadata["numerics"])
    assert fingerprint["portable"] == "true"  # the shipped fixture was recorded portably
    same = _copy_with(tmp_path / "same.mcap", numerics=numerics.encode(
        {**fingerprint, "cpu_model": "Some Other CPU", "simd_found": ""}))
    assert not [n for n in read_runs([FIXTURE, same])[1] if "numeric" in n]
    other = _copy_with(tmp_path / "other.mcap", numerics=numerics.encode(
        {**fingerprint, "portable": "false", "simd_enabled": "X86_V3"}))
    notes = [n for n in read_runs([FIXTURE, other])[1] if "numeric" in n]
    assert len(notes) == 1 and "2 numeric fingerprints" in notes[0]
    assert ("portable 'false' vs 'true', simd_enabled 'X86_V3' vs ''" in notes[0]
            or "portable 'true' vs 'false', simd_enabled '' vs 'X86_V3'" in notes[0]), notes[0]


def test_verify_prints_the_fingerprint(capsys: pytest.CaptureFixture[str]) -> None:
    from scps.cli import main

    assert main(["verify", str(FIXTURE)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("numerics here: portable, numpy ")
    assert f"{FIXTURE}: recorded under portable, numpy " in out
    assert "other numerics" not in out


def test_restart_happens_once_and_only_when_needed(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple[str, list[str], dict[str, str]]] = []
    monkeypatch.setattr(os, "execve", lambda path, args, env: calls.append((path, args, env)))
    monkeypatch.setattr(numerics, "START_ENVIRONMENT", {})  # as a process started natively
    monkeypatch.delenv(numerics.REEXEC_VAR, raising=False)
    monkeypatch.setenv(numerics.PORTABLE_VAR, "0")
    numerics.restart_process(["-c", "pass"])
    assert calls == []  # opted out
    monkeypatch.setenv(numerics.PORTABLE_VAR, "1")
    numerics.restart_process(["-c", "pass"])
    (path, args, env), = calls
    assert path == sys.executable and args == [sys.executable, "-c", "pass"]
    assert env[numerics.REEXEC_VAR] == "1" and numerics._is_portable(env)
    monkeypatch.setenv(numerics.REEXEC_VAR, "1")  # the restarted process itself: never again
    numerics.restart_process(["-c", "pass"])
    assert len(calls) == 1
    monkeypatch.delenv(numerics.REEXEC_VAR)
    monkeypatch.setattr(numerics, "START_ENVIRONMENT", numerics.portable_variables({}))
    numerics.restart_process(["-c", "pass"])  # started portable: nothing to do
    assert len(calls) == 1
