"""Portable numerics: the same floating-point bytes on every x86-64 CPU, and the numeric fingerprint.

The last bits of ``exp``, ``log``, ``sin``, ``tanh``, ``pow``, a dot product or a matrix product
depend on the CPU a process runs on, through four run-time dispatchers:

- numpy's SIMD loops (``X86_V3`` = AVX2, ``X86_V4`` / ``AVX512_*`` = AVX-512) above its compiled
  baseline (``X86_V2``), capped by ``NPY_DISABLE_CPU_FEATURES``;
- glibc's libm (used by numpy without SIMD loops, and by Python's ``math``), which takes FMA
  variants of ``exp``, ``log``, ``sin``, ``pow``... where the CPU has FMA, capped by
  ``GLIBC_TUNABLES=glibc.cpu.hwcaps=-FMA,...``;
- OpenBLAS (numpy's and scipy's ``dot`` / ``@``), pinned by ``OPENBLAS_CORETYPE``;
- torch (``scps train``): ATen's vector kernels (``ATEN_CPU_CAPABILITY``), MKL
  (``MKL_CBWR``) and oneDNN (``ONEDNN_MAX_CPU_ISA``).

All four read their setting once, when the process (or the library) starts, so *portable mode* is
a property of a process's environment at start-up: :func:`portable_environment` is the
environment that caps each of them at the x86-64-v2 code paths every x86-64-v2 CPU has; the
``scps`` command starts itself again under it unless ``SCPS_PORTABLE=0`` (or ``--no-portable``)
opts out; child processes inherit it. From Python, start the interpreter under it::

    eval "$(python -m scps.portable)"   # exports the portable variables in this shell
    python my_script.py

:func:`fingerprint` says what a process runs under (it goes into every log), and
:func:`in_effect` whether that is portable. The variables the parent had at start-up are what its
worker processes get (:func:`worker_environment`), so a pool never mixes numerics.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path

#: ``0`` / ``false`` / ``no`` / ``off``: the ``scps`` command runs with the host's own numerics
PORTABLE_VAR = "SCPS_PORTABLE"
#: set by the ``scps`` command in the process it starts again, so it never loops
REEXEC_VAR = "SCPS_NUMERICS_REEXEC"
#: numpy's own switch for its SIMD dispatch targets
NUMPY_VAR = "NPY_DISABLE_CPU_FEATURES"
GLIBC_VAR = "GLIBC_TUNABLES"
#: glibc's x86 hwcaps tunable, and the features it must hide from libm's dispatch (both spellings:
#: glibc >= 2.33 names them ``FMA``, 2.26-2.32 ``FMA_Usable``; unknown names are ignored)
GLIBC_HWCAPS = "glibc.cpu.hwcaps"
GLIBC_HIDDEN = ("-FMA", "-FMA4", "-AVX2_Usable", "-FMA_Usable", "-FMA4_Usable")
#: libraries that pick kernels by CPU model, pinned to the x86-64-v2 ones
PINNED: dict[str, str] = {
    "OPENBLAS_CORETYPE": "Nehalem",
    "ATEN_CPU_CAPABILITY": "default",
    "MKL_CBWR": "COMPATIBLE",
    "ONEDNN_MAX_CPU_ISA": "SSE41",
}
#: every variable that decides a process's numerics
VARIABLES = (NUMPY_VAR, GLIBC_VAR, *PINNED)


def _start_environment() -> dict[str, str]:
    """This process's :data:`VARIABLES` as the libraries read them: ``os.environ`` when ``scps``
    is first imported (before numpy, torch), and ``GLIBC_TUNABLES`` as the process was started
    with (``/proc/self/environ``: glibc reads it only then)."""
    values = {k: os.environ[k] for k in VARIABLES if k in os.environ}
    try:
        start = Path("/proc/self/environ").read_bytes().split(b"\0")
    except OSError:
        return values
    values.pop(GLIBC_VAR, None)
    prefix = GLIBC_VAR.encode() + b"="
    for item in start:
        if item.startswith(prefix):
            values[GLIBC_VAR] = item[len(prefix):].decode(errors="replace")
    return values


#: this process's values of :data:`VARIABLES` at start-up (see :func:`_start_environment`)
START_ENVIRONMENT: dict[str, str] = _start_environment()
_OFF = ("0", "false", "no", "off")


# ------------------------------------------------------------------------------ environment
def requested(environ: Mapping[str, str] | None = None) -> bool:
    """Whether ``SCPS_PORTABLE`` leaves portable mode on (it is unless set to 0/false/no/off)."""
    value = (os.environ if environ is None else environ).get(PORTABLE_VAR, "")
    return value.strip().lower() not in _OFF


@lru_cache(maxsize=1)
def dispatch_targets() -> tuple[str, ...]:
    """numpy's SIMD dispatch targets above its baseline (``X86_V3``, ``X86_V4``, ...)."""
    from numpy._core._multiarray_umath import __cpu_dispatch__

    return tuple(__cpu_dispatch__)


def _merged_words(current: str, required: Sequence[str], sep: str) -> str:
    words = [w for w in current.replace(",", " ").split() if w] if sep == " " else \
        [w for w in current.split(sep) if w]
    return sep.join(words + [w for w in required if w not in words])


def _glibc_tunables(current: str) -> str:
    """``current`` (``name=value:name=value``) with :data:`GLIBC_HIDDEN` added to the hwcaps."""
    parts = [p for p in current.split(":") if p]
    for k, part in enumerate(parts):
        name, _, value = part.partition("=")
        if name == GLIBC_HWCAPS:
            parts[k] = f"{name}={_merged_words(value, GLIBC_HIDDEN, ',')}"
            return ":".join(parts)
    return ":".join([*parts, f"{GLIBC_HWCAPS}={','.join(GLIBC_HIDDEN)}"])


def portable_variables(environ: Mapping[str, str] | None = None) -> dict[str, str]:
    """The values of :data:`VARIABLES` in portable mode, kept from ``environ`` where they already
    disable more (the dispatch targets already disabled stay disabled: an emulated AVX2 host and
    a real AVX-512 one end on the same code paths)."""
    environ = os.environ if environ is None else environ
    return {NUMPY_VAR: _merged_words(environ.get(NUMPY_VAR, ""), dispatch_targets(), " "),
            GLIBC_VAR: _glibc_tunables(environ.get(GLIBC_VAR, "")), **PINNED}


def portable_environment(environ: Mapping[str, str] | None = None) -> dict[str, str]:
    """``environ`` (default: this process's) with the portable values of :data:`VARIABLES`."""
    environ = os.environ if environ is None else environ
    return {**environ, **portable_variables(environ)}


def _is_portable(values: Mapping[str, str]) -> bool:
    """Whether environment ``values`` (of :data:`VARIABLES`) cap every dispatcher."""
    return values == {**values, **portable_variables(values)}


def worker_environment() -> dict[str, str]:
    """The numeric variables a worker process must start with to compute as this one does:
    this process's start-up values (:data:`START_ENVIRONMENT`)."""
    return dict(START_ENVIRONMENT)


@contextmanager
def workers_inherit() -> Iterator[None]:
    """Within the block, ``os.environ``'s numeric variables are this process's start-up values,
    so processes started in it (a multiprocessing pool, ``SubprocVecEnv``) compute as this one."""
    saved = {k: os.environ.get(k) for k in VARIABLES}
    for key in VARIABLES:
        os.environ.pop(key, None)
    os.environ.update(START_ENVIRONMENT)
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def restart_portable(argv: Sequence[str]) -> None:
    """Start the ``scps`` command again under :func:`portable_environment` (``os.execve``),
    unless portable mode is off, already in effect, or this process already is the restarted one.

    Args:
        argv: the command's arguments (``sys.argv[1:]``).
    """
    restart_process([*_interpreter_options(), "-c",
                     "import sys; from scps.cli import main; sys.exit(main())", *argv])


def restart_process(arguments: Sequence[str]) -> None:
    """Replace this process by ``python arguments...`` under :func:`portable_environment`, unless
    ``SCPS_PORTABLE`` turns portable mode off, it is in effect from start-up, or this process was
    itself started so (``SCPS_NUMERICS_REEXEC``: never a loop).

    Args:
        arguments: the interpreter's arguments (for this same program: ``sys.orig_argv[1:]``).
    """
    if not requested() or os.environ.get(REEXEC_VAR) or _is_portable(START_ENVIRONMENT):
        return
    env = {**portable_environment(), REEXEC_VAR: "1"}
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, *arguments], env)


def _interpreter_options() -> list[str]:
    """This interpreter's ``-X`` / ``-W`` options (kept across the restart)."""
    options = [f"-W{w}" for w in sys.warnoptions]
    for key, value in sys._xoptions.items():
        options.append(f"-X{key}" if value is True else f"-X{key}={value}")
    return options


# ------------------------------------------------------------------------------ what is in effect
def enabled_targets() -> list[str]:
    """numpy's dispatch targets enabled in this process (empty when capped at the baseline)."""
    from numpy._core._multiarray_umath import __cpu_features__

    return [t for t in dispatch_targets() if __cpu_features__.get(t)]


@lru_cache(maxsize=1)
def found_targets() -> tuple[str, ...]:
    """numpy's dispatch targets this CPU supports (whatever this process disabled)."""
    if not START_ENVIRONMENT.get(NUMPY_VAR, "").strip():
        return tuple(enabled_targets())
    env = {k: v for k, v in os.environ.items() if k != NUMPY_VAR}
    code = ("from numpy._core._multiarray_umath import __cpu_features__ as f, "
            "__cpu_dispatch__ as d; print(' '.join(t for t in d if f.get(t)))")
    try:
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                             text=True, check=True, timeout=60).stdout
    except (OSError, subprocess.SubprocessError):
        return ("unknown",)
    return tuple(out.split())


@lru_cache(maxsize=1)
def openblas_core() -> str:
    """The kernel family numpy's bundled OpenBLAS runs (``Nehalem``, ``Haswell``, ``SkylakeX``...),
    ``unknown`` for a numpy without it."""
    import ctypes

    import numpy as np

    libs = sorted((Path(np.__file__).parent.parent / "numpy.libs").glob("libscipy_openblas*.so*"))
    for lib in libs:
        try:
            handle = ctypes.CDLL(str(lib))
        except OSError:
            continue
        for symbol in ("scipy_openblas_get_corename64_", "scipy_openblas_get_corename"):
            function = getattr(handle, symbol, None)
            if function is not None:
                function.restype = ctypes.c_char_p
                return str(function().decode())
    return "unknown"


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``, else :func:`platform.processor`)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.partition(":")[2].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def in_effect() -> bool:
    """Whether this process computes portably: numpy's dispatch at its baseline, OpenBLAS on the
    pinned kernels, and the libm / torch variables set since start-up."""
    return (not enabled_targets() and openblas_core() in (PINNED["OPENBLAS_CORETYPE"], "unknown")
            and _is_portable(START_ENVIRONMENT))


def fingerprint() -> dict[str, str]:
    """What this process's floating-point results depend on (all values strings)."""
    import numpy as np
    from numpy._core._multiarray_umath import __cpu_baseline__

    libc, libc_version = platform.libc_ver()
    return {
        "portable": "true" if in_effect() else "false",
        "numpy": np.__version__,
        "numpy_baseline": " ".join(__cpu_baseline__),
        "simd_found": " ".join(found_targets()),
        "simd_enabled": " ".join(enabled_targets()),
        "openblas_core": openblas_core(),
        "environment": json.dumps(START_ENVIRONMENT, sort_keys=True),
        "cpu_model": cpu_model(),
        "libc": f"{libc} {libc_version}".strip() or "unknown",
        "platform": platform.platform(),
        "machine": platform.machine(),
    }


#: the fingerprint fields on which the bytes depend in portable mode; otherwise also these
IDENTITY_PORTABLE = ("portable", "numpy", "numpy_baseline", "libc", "machine")
IDENTITY_HOST = ("simd_enabled", "openblas_core", "cpu_model")


def identity(fingerprint: Mapping[str, str]) -> dict[str, str]:
    """The part of a fingerprint two runs must share to give the same bytes: in portable mode
    numpy's version and baseline, the C library and the architecture; otherwise also the SIMD
    targets in effect, the OpenBLAS kernels and the CPU model."""
    keys = IDENTITY_PORTABLE + ((IDENTITY_HOST) if fingerprint.get("portable") != "true" else ())
    return {k: fingerprint.get(k, "unknown") for k in keys}


def encode(fingerprint: Mapping[str, str]) -> str:
    """A fingerprint as the one JSON string a log's metadata holds."""
    return json.dumps(dict(fingerprint), sort_keys=True)


def decode(text: str | None) -> dict[str, str]:
    """A log's fingerprint (empty for a log recorded before fingerprints, or an unreadable one)."""
    try:
        value = json.loads(text or "{}")
    except json.JSONDecodeError:
        return {}
    return {str(k): str(v) for k, v in value.items()} if isinstance(value, dict) else {}


def differences(a: Mapping[str, str], b: Mapping[str, str]) -> list[str]:
    """``"<field> <a> vs <b>"`` for each field of either fingerprint's identity on which they
    differ, in :data:`IDENTITY_PORTABLE` + :data:`IDENTITY_HOST` order (a missing fingerprint
    differs from any other)."""
    if not a or not b:
        return [] if not a and not b else ["fingerprint missing in one of them"]
    keys = set(identity(a)) | set(identity(b))
    return [f"{k} {a.get(k, 'unknown')!r} vs {b.get(k, 'unknown')!r}"
            for k in (*IDENTITY_PORTABLE, *IDENTITY_HOST) if k in keys and a.get(k) != b.get(k)]


def describe(fingerprint: Mapping[str, str]) -> str:
    """One line for people: ``portable, numpy 2.4.6 (SIMD X86_V2 only), glibc 2.36, <CPU>``."""
    if not fingerprint:
        return "no numeric fingerprint (recorded before scps had them)"
    mode = "portable" if fingerprint.get("portable") == "true" else "NOT portable"
    simd = fingerprint.get("simd_enabled") or "none"
    return (f"{mode}, numpy {fingerprint.get('numpy')} (baseline {fingerprint.get('numpy_baseline')},"
            f" SIMD targets enabled: {simd}, found: {fingerprint.get('simd_found') or 'none'}),"
            f" OpenBLAS {fingerprint.get('openblas_core')}, {fingerprint.get('libc')},"
            f" {fingerprint.get('cpu_model')}, {fingerprint.get('platform')}")


def shell_exports(environ: Mapping[str, str] | None = None) -> str:
    """``export NAME=value`` lines of :func:`portable_variables`, for ``eval`` in a shell."""
    import shlex

    return "\n".join(f"export {k}={shlex.quote(v)}" for k, v in portable_variables(environ).items())
