"""Where a replay's Rerun recording goes: a file, a new viewer, a running viewer, a web viewer.

Every wait is bounded and every failure is one :class:`ScpsError` line:

* ``save``: an .rrd written under a temporary name and renamed when complete.
* ``spawn``: a native viewer started from the ``rerun`` binary that rerun-sdk ships (or the one on
  PATH), bound to 127.0.0.1 and detached so it stays open after ``scps`` exits. It is refused up
  front without a display or a binary; a viewer that exits at start-up is reported with its own
  error line.
* ``connect``: a running viewer; refused at once when nothing listens at the address or (for
  ``rerun+http://``) what listens does not answer an HTTP/2 preface as a gRPC server does.
* ``serve-web``: the ``rerun`` binary as a child process serving the web viewer and a gRPC proxy
  (both bound to 127.0.0.1 unless asked otherwise); the recording is sent, the URL printed, and
  the server runs until Ctrl-C or SIGTERM, then is stopped.

A recording is sent to a viewer from a forked child process that is killed after
:data:`SEND_TIMEOUT_S` seconds: Rerun's gRPC client waits without bound for a server that stops
answering, and blocks the exit of the process it runs in. (Without ``fork``, e.g. on Windows,
the sending runs in-process and that one wait is not bounded.)
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Literal
from urllib.parse import urlsplit

import rerun as rr
import rerun.blueprint as rrb

from scps.errors import FieldError, ScpsError
from scps.outputs import atomic_output

APP_ID = "scps_replay"
#: Rerun's default gRPC port (``rerun`` listens there; ``--spawn`` reuses a viewer found there)
VIEWER_PORT = 9876
#: Rerun's default web viewer port
WEB_PORT = 9090
LOOPBACK = "127.0.0.1"
#: longest wait for a TCP answer from a viewer address, seconds
CONNECT_TIMEOUT_S = 5.0
#: longest wait for a started viewer or server to listen, seconds
START_TIMEOUT_S = 20.0
#: how long a started viewer must stay up after it listens to count as started, seconds
SETTLE_S = 1.0
#: longest wait for the whole recording to reach the viewer, seconds
SEND_TIMEOUT_S = 60.0
#: longest wait for a stopped server to exit before it is killed, seconds
STOP_TIMEOUT_S = 10.0

SinkKind = Literal["save", "spawn", "connect", "serve-web"]


@dataclass(frozen=True)
class Sink:
    """Where a recording goes.

    Attributes:
        kind: ``save`` (an .rrd file), ``spawn`` (a new native viewer), ``connect`` (a running
            viewer) or ``serve-web`` (a web viewer served from this machine).
        target: the file for ``save``, the gRPC URL for ``connect``, None otherwise.
        web_port: the web viewer's HTTP port (``serve-web``).
        grpc_port: the gRPC proxy's port (``serve-web``).
        bind: the address both ``serve-web`` servers listen on.
    """

    kind: SinkKind
    target: str | None = None
    web_port: int = WEB_PORT
    grpc_port: int = VIEWER_PORT
    bind: str = LOOPBACK


_GRPC_URL = re.compile(r"^rerun(\+https?)?://[^/\s]+/proxy$")
_HOST_PORT = re.compile(r"^[A-Za-z0-9.\-]+:\d{1,5}$")


def grpc_url(address: str) -> str:
    """The viewer URL of ``--connect ADDR``.

    Args:
        address: ``rerun+http://HOST:PORT/proxy`` (also ``rerun://``, ``rerun+https://``), or
            the shorthand ``HOST:PORT`` for ``rerun+http://HOST:PORT/proxy``.

    Raises:
        ScpsError: anything else.
    """
    if _GRPC_URL.match(address):
        return address
    if _HOST_PORT.match(address):
        return f"rerun+http://{address}/proxy"
    raise FieldError("connect", f": {address!r} is not a viewer address; expected "
                     "rerun+http://HOST:PORT/proxy or HOST:PORT")


def host_port(url: str) -> tuple[str, int]:
    """(host, port) of a viewer URL; the port defaults to 443 for ``rerun://`` and
    ``rerun+https://`` and 80 for ``rerun+http://``.

    Raises:
        ScpsError: the port is not a number in 1..65535.
    """
    parts = urlsplit(url)
    try:
        port = parts.port
    except ValueError:
        port = 0
    if port is None:
        port = 80 if parts.scheme == "rerun+http" else 443
    if not 1 <= port <= 65535:
        raise FieldError("connect", f": {url!r} has no valid port (1..65535)")
    return str(parts.hostname), port


def check_port(field: str, port: int) -> int:
    """``port`` if it is in 1..65535, else a FieldError naming ``field``."""
    if not 1 <= port <= 65535:
        raise FieldError(field, f"must be a port number in 1..65535, got {port}")
    return port


def answers(host: str, port: int, timeout_s: float = CONNECT_TIMEOUT_S) -> OSError | None:
    """None if something accepts a TCP connection at ``host:port`` within ``timeout_s``, else
    the error."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return None
    except OSError as err:
        return err


def _reason(err: OSError) -> str:
    return err.strerror or str(err) or type(err).__name__


#: the HTTP/2 client preface and an empty SETTINGS frame (RFC 9113, section 3.4)
_H2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])
_H2_SETTINGS = 4


def speaks_grpc(host: str, port: int, timeout_s: float = CONNECT_TIMEOUT_S) -> str | None:
    """None if the server at ``host:port`` answers an HTTP/2 (cleartext gRPC) preface with a
    SETTINGS frame within ``timeout_s``, else why not.

    Rerun's gRPC client waits forever for a server that accepts TCP connections but never
    answers (and so does the interpreter's exit), so an address is checked before it is used.
    """
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as sock:
            sock.sendall(_H2_PREFACE)
            head = b""
            while len(head) < 9:
                chunk = sock.recv(9 - len(head))
                if not chunk:
                    return "it closed the connection"
                head += chunk
    except TimeoutError:
        return f"no gRPC answer within {timeout_s:g} s"
    except OSError as err:
        return _reason(err)
    return None if head[3] == _H2_SETTINGS else "it does not speak gRPC (HTTP/2)"


# ----------------------------------------------------------------------------- the binary
def viewer_binary() -> Path | None:
    """The ``rerun`` executable shipped in the rerun-sdk wheel (``rerun_cli/rerun``), else the
    one on PATH, else None."""
    try:
        import rerun_cli

        shipped = Path(rerun_cli.__file__).parent / "rerun"
        if shipped.is_file() and os.access(shipped, os.X_OK):
            return shipped
    except ImportError:
        pass
    found = shutil.which("rerun")
    return Path(found) if found else None


def _field(kind: str) -> str:
    """The field (the ``replay`` option's destination) of a sink kind: ``serve-web`` ->
    ``serve_web``."""
    return kind.replace("-", "_")


def _require_binary(kind: str) -> Path:
    binary = viewer_binary()
    if binary is None:
        raise FieldError(_field(kind), ": the Rerun viewer binary was not found (rerun-sdk ships "
                         "it as rerun_cli/rerun; or put `rerun` on PATH); {save} FILE.rrd needs "
                         "none", ("save",))
    return binary


def has_display() -> bool:
    """False on Linux without an X11 or Wayland display (a native window cannot open)."""
    if not sys.platform.startswith("linux"):
        return True
    return any(os.environ.get(name) for name in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"))


def _error_line(log: IO[str]) -> str:
    """The viewer's own reason for exiting: its last ``Error:`` line, else its last line."""
    log.seek(0)
    lines = [re.sub(r"\x1b\[[0-9;]*m", "", line).strip() for line in log.read().splitlines()]
    lines = [line for line in lines if line]
    errors = [line for line in lines if line.startswith("Error")]
    return (errors or lines or ["no output"])[-1]


@dataclass
class Started:
    """A started ``rerun`` process and its captured output."""

    process: subprocess.Popen[bytes]
    log: IO[str]


def start_rerun(what: str, args: list[str], port: int, *, detach: bool) -> Started:
    """Start the ``rerun`` binary with ``args`` and wait (bounded) until it listens on ``port``
    and stays up for :data:`SETTLE_S`.

    Args:
        what: the option that asked for it, for messages (``spawn``, ``serve-web``).
        args: command-line arguments after the binary.
        port: the gRPC port it listens on, on 127.0.0.1.
        detach: start it in its own session, so that it outlives this process.

    Raises:
        ScpsError: no binary, it exited (its error line is quoted) or did not listen in time.
    """
    binary = _require_binary(what)
    log = tempfile.TemporaryFile("w+", prefix="scps-rerun-")  # noqa: SIM115 - outlives this call
    env = {**os.environ, "RERUN_APP_ONLY": "true"}
    command = [str(binary), *args] if detach else _dies_with_this_process([str(binary), *args])
    try:
        process = subprocess.Popen(command, stdin=subprocess.DEVNULL,
                                   stdout=log, stderr=log, env=env, start_new_session=detach)
    except OSError as err:
        log.close()
        raise FieldError(_field(what), f": cannot start {binary}: {_reason(err)}") from None
    started = Started(process, log)
    try:
        _wait_until_up(what, started, port)
    except BaseException:
        stop(started)
        raise
    return started


#: run by the interpreter before it becomes the viewer: ask Linux for SIGTERM when the parent
#: (this process) dies, also of SIGKILL, then exec the viewer (the request survives exec); if
#: the parent already died, do not start at all
_PARENT_DEATH_SHIM = (
    "import ctypes, os, signal, sys\n"
    "ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG\n"
    "if os.getppid() != int(sys.argv[1]):\n"
    "    sys.exit(0)\n"
    "os.execv(sys.argv[2], sys.argv[2:])\n"
)


def _dies_with_this_process(command: list[str]) -> list[str]:
    """``command`` wrapped so that the child ends when this process ends, however it ends (a
    SIGKILL of ``scps replay --serve-web`` left its viewer server running). Linux only: the
    command as is elsewhere."""
    if not sys.platform.startswith("linux"):
        return command
    return [sys.executable, "-c", _PARENT_DEATH_SHIM, str(os.getpid()), *command]


def _wait_until_up(what: str, started: Started, port: int) -> None:
    deadline = time.monotonic() + START_TIMEOUT_S
    while answers(LOOPBACK, port, timeout_s=0.5) is not None:
        if started.process.poll() is not None:
            raise FieldError(_field(what), f": the Rerun viewer exited: "
                             f"{_error_line(started.log)}")
        if time.monotonic() > deadline:
            raise FieldError(_field(what), f": the Rerun viewer did not listen on port {port} "
                             f"within {START_TIMEOUT_S:g} s")
        time.sleep(0.1)
    try:
        started.process.wait(timeout=SETTLE_S)
    except subprocess.TimeoutExpired:
        return
    raise FieldError(_field(what), f": the Rerun viewer exited: {_error_line(started.log)}")


def stop(started: Started) -> None:
    """Stop a started ``rerun`` process (SIGINT, then SIGKILL after :data:`STOP_TIMEOUT_S`)."""
    process = started.process
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    started.log.close()


# ----------------------------------------------------------------------------- sending
def new_recording(application_id: str = APP_ID) -> rr.RecordingStream:
    """A fresh recording stream (its own random recording id), not connected to anything."""
    return rr.RecordingStream(application_id, recording_id=uuid.uuid4())


#: what logs a recording: called with an open recording stream
LogFn = Callable[[rr.RecordingStream], None]


def _spawn_url() -> str:
    """``--spawn``: reuse a viewer on the default port, else start one (detached, 127.0.0.1)."""
    if answers(LOOPBACK, VIEWER_PORT, timeout_s=0.5) is not None:
        if not has_display():
            raise FieldError("spawn", ": no display (DISPLAY and WAYLAND_DISPLAY are unset); use "
                             "{serve_web} to view in a browser, or {save} FILE.rrd",
                             ("serve_web", "save"))
        started = start_rerun("spawn", ["--port", str(VIEWER_PORT), "--bind", LOOPBACK,
                                        "--expect-data-soon"], VIEWER_PORT, detach=True)
        started.log.close()  # the viewer keeps running; its output is no longer ours to read
    return f"rerun+http://{LOOPBACK}:{VIEWER_PORT}/proxy"


def check_viewer(url: str) -> None:
    """``--connect``: refused at once when nothing answers at the address, or (cleartext
    ``rerun+http://`` only) when what answers does not speak gRPC."""
    host, port = host_port(url)
    err = answers(host, port)
    if err is not None:
        raise FieldError("connect", f": no Rerun viewer answers at {host}:{port} "
                         f"({_reason(err)})")
    if url.startswith("rerun+http://"):
        problem = speaks_grpc(host, port)
        if problem is not None:
            raise FieldError("connect", f": {host}:{port} is not a Rerun viewer ({problem})")


def _serve_web(sink: Sink) -> Started:
    """``--serve-web``: the web viewer and a gRPC proxy as a child process."""
    for field, port in (("web_port", sink.web_port), ("grpc_port", sink.grpc_port)):
        if answers(LOOPBACK, port, timeout_s=0.5) is None:
            raise FieldError("serve_web", f": port {port} is already in use (choose another "
                             f"{{{field}}})", (field,))
    return start_rerun("serve-web", [
        "--serve-web", "--bind", sink.bind, "--port", str(sink.grpc_port),
        "--web-viewer-port", str(sink.web_port)], sink.grpc_port, detach=False)


def web_url(sink: Sink) -> str:
    """The address to open in a browser for a ``serve-web`` sink."""
    host = LOOPBACK if sink.bind in ("0.0.0.0", "::") else sink.bind
    return (f"http://{host}:{sink.web_port}/?url=rerun%2Bhttp%3A%2F%2F{host}%3A"
            f"{sink.grpc_port}%2Fproxy")


def save(path: Path, blueprint: rrb.Blueprint, log: LogFn, application_id: str = APP_ID) -> None:
    """Log a recording to an .rrd file, under a temporary name renamed when complete
    (:func:`scps.outputs.atomic_output`): an interrupted replay leaves no complete-looking file."""
    with atomic_output(path) as partial:
        rec = new_recording(application_id)
        with _write_errors(path):
            rec.save(partial)
            rec.send_blueprint(blueprint, make_active=True, make_default=True)
        try:
            log(rec)  # this project's code: an error in it is a bug, not a failed write
            with _write_errors(path):
                rec.flush()
        finally:
            rec.disconnect()


@contextlib.contextmanager
def _write_errors(path: Path) -> Iterator[None]:
    """Rerun's file writer reports a failed write (a full disk) as a RuntimeError from the
    calls that reach it (``save``, ``flush``): one error line naming ``path``."""
    try:
        yield
    except RuntimeError as err:
        raise ScpsError(f"cannot write {path}: {err} (is the disk full?); nothing was "
                        "saved") from None


def stream(url: str, blueprint: rrb.Blueprint, log: LogFn, timeout_s: float,
           application_id: str = APP_ID) -> None:
    """Log a recording to the gRPC server at ``url`` from a forked child process, waiting at most
    ``timeout_s`` for it to be sent.

    Rerun's gRPC client waits without bound for a server that stops answering, and blocks the
    exit of its process, so the sending runs in a child that is killed when it overruns.

    Raises:
        ScpsError: the child failed (its error's first line) or overran.
    """
    if "fork" not in multiprocessing.get_all_start_methods():
        _send(url, blueprint, log, application_id)
        return
    context = multiprocessing.get_context("fork")
    reader, writer = context.Pipe(duplex=False)

    def send() -> None:
        try:
            _send(url, blueprint, log, application_id)
            writer.send(None)
        except BaseException as err:  # noqa: BLE001 - reported by the parent
            writer.send(_first_line(err) if isinstance(err, ScpsError)
                        else f"{type(err).__name__}: {_first_line(err)}")
        finally:
            os._exit(0)

    child = context.Process(target=send, name="scps-rerun-send", daemon=True)
    child.start()
    writer.close()
    try:
        message = reader.recv() if reader.poll(timeout_s) else TimeoutError
    except EOFError:
        message = f"the sending process died (exit code {child.exitcode})"
    finally:
        reader.close()
        if message is not None:
            child.kill()
        child.join()
    if message is TimeoutError:
        raise ScpsError(f"could not send the recording to {url}: no answer within "
                        f"{timeout_s:g} s")
    if message is not None:
        raise ScpsError(f"could not send the recording to {url}: {message}")


def _send(url: str, blueprint: rrb.Blueprint, log: LogFn, application_id: str) -> None:
    rec = new_recording(application_id)
    rec.connect_grpc(url)
    rec.send_blueprint(blueprint, make_active=True, make_default=True)
    log(rec)
    rec.flush()
    rec.disconnect()  # returns once everything is sent


def send_recording(sink: Sink, blueprint: rrb.Blueprint, log: LogFn,
                   application_id: str = APP_ID) -> None:
    """Log a recording of ``application_id`` with ``log`` and deliver it to ``sink`` with
    ``blueprint`` as its active and default layout, every wait bounded (see the module
    docstring). A viewer shows the layout it first saw for an application id, so recordings
    with different layouts need different ids (``replay.viewer.application_id``). A
    ``serve-web`` sink then serves until Ctrl-C or SIGTERM and stops its server.

    Raises:
        ScpsError: the viewer cannot be reached or started, or the recording not delivered.
    """
    if sink.kind == "save":
        save(Path(str(sink.target)), blueprint, log, application_id)
    elif sink.kind == "connect":
        check_viewer(str(sink.target))
        stream(str(sink.target), blueprint, log, SEND_TIMEOUT_S, application_id)
    elif sink.kind == "spawn":
        stream(_spawn_url(), blueprint, log, SEND_TIMEOUT_S, application_id)
    else:
        served = _serve_web(sink)
        try:
            stream(f"rerun+http://{LOOPBACK}:{sink.grpc_port}/proxy", blueprint, log,
                   SEND_TIMEOUT_S, application_id)
            wait_for_stop(served, ready=lambda: print(
                f"serving the Rerun web viewer at {web_url(sink)} (Ctrl-C to stop)", flush=True))
        finally:
            stop(served)


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def wait_for_stop(served: Started, poll: Callable[[], None] = lambda: time.sleep(0.2),
                  ready: Callable[[], None] = lambda: None) -> None:
    """Call ``ready`` (which tells the user how to stop), then block until Ctrl-C or SIGTERM
    (or the server exits on its own). ``ready`` runs once the handlers are in place, so a stop
    that follows its message at once is a stop, not an interrupted run."""
    stopped = False

    def on_term(signum: int, frame: object) -> None:
        nonlocal stopped
        stopped = True

    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        ready()
        while not stopped and served.process.poll() is None:
            poll()
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
    if served.process.poll() is not None and not stopped:
        raise FieldError("serve_web", f": the Rerun server exited: {_error_line(served.log)}")
