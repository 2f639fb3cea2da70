"""Ctrl-C on the command line that cannot be lost.

Python raises ``KeyboardInterrupt`` wherever the interpreter is when SIGINT arrives.  If that
is inside a finalizer (``__del__``), a weakref or garbage-collector callback — of which
numba runs many while it compiles — the exception is printed as "Exception ignored" and
dropped, and the command goes on.  :func:`installed` puts a SIGINT handler in place that
also *records* the interrupt; the run loop calls :func:`check` at every iteration, and the
block itself raises a recorded interrupt when it ends, so an interrupt that was dropped is
raised again at the next iteration or when the command returns.

Only the command line installs the handler, for the duration of one command (the
previous handler is restored afterwards), and :func:`check` acts only on the main thread:
importing granular, or running it from Python, leaves SIGINT to Python's own handling, and
:func:`check` is then a no-op.
"""
from __future__ import annotations

import contextlib
import signal
import threading

# a plain flag, not a threading.Event: the handler runs on the main thread between bytecodes,
# and an Event's lock could be held by the very code the handler interrupted
_requested = [False]


def _handler(signum, frame):
    _requested[0] = True
    raise KeyboardInterrupt


@contextlib.contextmanager
def installed():
    """Record SIGINT (and raise it) while the block runs, and raise a recorded one when the
    block ends.  A no-op outside the main thread, and where SIGINT is ignored (a job started
    in the background or under ``nohup``: it is meant not to stop on Ctrl-C)."""
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) in (signal.SIG_IGN, None)):
        yield
        return
    _requested[0] = False
    previous = signal.signal(signal.SIGINT, _handler)
    try:
        yield
        if _requested[0]:
            raise KeyboardInterrupt   # dropped somewhere after the loop's last check
    finally:
        signal.signal(signal.SIGINT, previous)
        _requested[0] = False


def check() -> None:
    """Raise ``KeyboardInterrupt`` on the main thread if an interrupt was recorded (and
    perhaps dropped); the record is then spent (one Ctrl-C, one interrupt)."""
    if _requested[0] and threading.current_thread() is threading.main_thread():
        _requested[0] = False
        raise KeyboardInterrupt
