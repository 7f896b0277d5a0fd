"""The worker process of :class:`record.runner.executors.ProcessPool`:
``python -m record.runner.pool_worker READ_FD WRITE_FD``.

It reads ``("init", sys.path, fast_sim, runner)`` and then units from ``READ_FD``, and answers
each unit with ``("episode", position, record)`` per finished episode and ``("done",)``, or
``("error", exception)``, on ``WRITE_FD``. Ctrl-C is the driver's to handle (it stops the
workers), and a worker whose driver is gone (its pipe closed) exits quietly: no traceback.
"""

from __future__ import annotations

import os
import pickle
import signal
import sys
from multiprocessing.connection import Connection
from typing import Any, NoReturn


def _gone() -> NoReturn:
    """The driver closed its end: leave at once, silently."""
    os._exit(0)


def _send(outbox: Connection, message: Any) -> None:
    try:
        outbox.send(message)
    except (BrokenPipeError, ConnectionResetError):
        _gone()
    except (pickle.PicklingError, TypeError, AttributeError) as err:
        if message[0] != "error":
            raise
        from scps.errors import ScpsError

        _send(outbox, ("error", ScpsError(f"a worker failed: {type(message[1]).__name__}: "
                                          f"{message[1]} ({err})")))


def _receive(inbox: Connection) -> Any:
    try:
        return inbox.recv()
    except (EOFError, OSError):
        _gone()


def serve(inbox: Connection, outbox: Connection) -> None:
    """Answer units until the driver sends None or goes away."""
    _, path, fast_sim, runner_name = _receive(inbox)
    sys.path[:] = path
    from record.runner.executors import resolve_runner
    from record.runner.work import init_worker

    init_worker(fast_sim)
    runner = resolve_runner(runner_name)
    while (unit := _receive(inbox)) is not None:
        try:
            for position, record in runner(unit):
                _send(outbox, ("episode", position, record))
        except SystemExit as exit_:
            from scps.errors import ScpsError

            _send(outbox, ("error", ScpsError(
                f"the simulation called sys.exit({exit_.code}) in a worker process while "
                f"simulating {unit.describe()}")))
            continue
        except Exception as err:  # noqa: BLE001 - handed to the driver, which raises it
            _send(outbox, ("error", err))
            continue
        _send(outbox, ("done",))


def main() -> None:
    """The process's entry point."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    read_fd, write_fd = int(sys.argv[1]), int(sys.argv[2])
    serve(Connection(read_fd, writable=False), Connection(write_fd, readable=False))


if __name__ == "__main__":
    main()
