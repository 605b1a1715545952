"""Ctrl-C and SIGTERM: recorded when they arrive, so that one is never lost.

Python turns SIGINT into a ``KeyboardInterrupt`` raised wherever the main thread happens to be.
Raised inside a finalizer or a weakref callback, it is printed as "Exception ignored" and
dropped; raised inside a callback that a compiled library runs (pycolmap's mappers poll for
Ctrl-C), it depends on the library whether it comes back out. Either way the run would go on
and end with exit code 0. So the handlers installed by :func:`install` record the signal before
they raise, and :func:`check` (called between stages and between units) raises again for a
recorded one: a swallowed interrupt stops the run at the next boundary, and the CLI's exit code
is 130 whenever one was recorded.
"""

from __future__ import annotations

import signal

_received: list[int] = []


def on_signal(signum: int, _frame: object) -> None:
    """The handler of SIGINT and SIGTERM: record the signal, then raise ``KeyboardInterrupt``
    (atomic writes roll back; SIGTERM, e.g. SLURM's time limit, ends the run like Ctrl-C)."""
    _received.append(signum)
    raise KeyboardInterrupt


def install() -> None:
    """:func:`on_signal` for SIGTERM, and for SIGINT unless the process was started with SIGINT
    ignored (a background job of a shell, ``nohup``): that choice is kept."""
    signal.signal(signal.SIGTERM, on_signal)
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, on_signal)


def received() -> bool:
    """Whether a SIGINT or SIGTERM arrived since the last :func:`reset`."""
    return bool(_received)


def check() -> None:
    """Raise ``KeyboardInterrupt`` if a signal was received (and perhaps swallowed since)."""
    if _received:
        raise KeyboardInterrupt


def reset() -> None:
    """Forget the signals received (at the start of a command)."""
    _received.clear()
