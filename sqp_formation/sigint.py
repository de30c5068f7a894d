"""Ctrl-C (SIGINT) held back while something must not be interrupted."""

import signal
from collections.abc import Iterator
from contextlib import contextmanager

_SIGINT = {signal.SIGINT}


@contextmanager
def held() -> Iterator[None]:
    """Block SIGINT in this thread for the block; a press meanwhile waits, and reaches the
    program's handler (or ``KeyboardInterrupt``) as the block ends, unless another thread
    of the process that does not block SIGINT takes it first (the kernel gives a process's
    signal to any such thread).

    The mask is read before it is changed: ``signal.pthread_sigmask`` runs the Python
    handlers of signals already caught (a press that another thread of the process took,
    say) once it has changed the mask, so a ``KeyboardInterrupt`` raised by the blocking
    call itself would otherwise leave SIGINT blocked for good.
    """
    before = signal.pthread_sigmask(signal.SIG_BLOCK, ())  # reads; may raise, changes nothing
    try:
        signal.pthread_sigmask(signal.SIG_BLOCK, _SIGINT)
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, before)
