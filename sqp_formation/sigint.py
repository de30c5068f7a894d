"""Ctrl-C (SIGINT) held back while something must not be interrupted, and threads that
never take it.

The kernel gives a process's SIGINT to any of its threads that does not block it, and a
thread starts with the signal mask of the thread that starts it. OSQP replaces the SIGINT
handler while it solves and loses a press that comes after its last check of its flag; so
the thread that solves holds SIGINT for the solve (``held``), and every other thread of the
process must block it for good (``start_deaf``, or a library's threads started within
``held``): a press then waits for the main thread.
"""

import signal
import threading

_SIGINT = {signal.SIGINT}
_NONE = ()


class held:  # lower case: used as ``with sigint.held():``, like a function
    """Block SIGINT in this thread for a ``with`` block; a press meanwhile waits, and
    reaches the program's handler (or ``KeyboardInterrupt``) as the block ends, unless
    another thread of the process that does not block SIGINT takes it first (the kernel
    gives a process's signal to any such thread).

    The mask is read before it is changed: ``signal.pthread_sigmask`` runs the Python
    handlers of signals already caught (a press that another thread of the process took,
    say) once it has changed the mask, so a ``KeyboardInterrupt`` raised by the blocking
    call itself would otherwise leave SIGINT blocked for good. A class with slots, not a
    generator context manager, because it wraps every OSQP solve (docs/benchmarks.md).
    """

    __slots__ = ("_before",)

    def __enter__(self) -> None:
        self._before = signal.pthread_sigmask(signal.SIG_BLOCK, _NONE)  # reads; may raise
        try:
            signal.pthread_sigmask(signal.SIG_BLOCK, _SIGINT)
        except BaseException:  # a press caught before: raised once SIGINT was blocked
            signal.pthread_sigmask(signal.SIG_SETMASK, self._before)
            raise

    def __exit__(self, *exc) -> None:
        signal.pthread_sigmask(signal.SIG_SETMASK, self._before)


def start_deaf(thread: threading.Thread) -> threading.Thread:
    """Start ``thread`` with SIGINT blocked in it for good (and in the threads it starts),
    so that a Ctrl-C never lands in it; returns ``thread``."""
    with held():
        thread.start()
    return thread
