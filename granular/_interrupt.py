"""Ctrl-C on the command line that cannot be lost.

Python raises ``KeyboardInterrupt`` wherever the interpreter is when SIGINT arrives.  If that
is inside a finalizer (``__del__``), a weakref or garbage-collector callback — of which
numba runs many while it compiles — the exception is printed as "Exception ignored" and
dropped, and the run goes on.  :func:`installed` puts a SIGINT handler in place that also
*records* the interrupt, and the run loop calls :func:`check` at every iteration, so an
interrupt that was dropped is raised again at the next iteration.

Only the command line installs the handler, for the duration of one command (the
previous handler is restored afterwards): importing granular, or running it from Python,
leaves SIGINT to Python's own handling, and :func:`check` is then a no-op.
"""
from __future__ import annotations

import contextlib
import signal
import threading

_requested = threading.Event()


def _handler(signum, frame):
    _requested.set()
    raise KeyboardInterrupt


@contextlib.contextmanager
def installed():
    """Record SIGINT (and raise it) while the block runs.  A no-op outside the main thread,
    and where SIGINT is ignored (a job started in the background or under ``nohup``: it is
    meant not to stop on Ctrl-C)."""
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) in (signal.SIG_IGN, None)):
        yield
        return
    _requested.clear()
    previous = signal.signal(signal.SIGINT, _handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        _requested.clear()


def check() -> None:
    """Raise ``KeyboardInterrupt`` if an interrupt was recorded (and perhaps dropped)."""
    if _requested.is_set():
        raise KeyboardInterrupt
