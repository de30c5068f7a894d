"""How a command ends on Ctrl-C: one line on stderr and exit status 130, and worker
processes that leave the signal to the command's own process."""

import signal
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING

from sqp_formation import sigint

if TYPE_CHECKING:
    from concurrent.futures import ProcessPoolExecutor


def interrupted(message: str) -> int:
    """Ignore any further Ctrl-C, print ``message`` to stderr and return 130.

    A second Ctrl-C while the command stops (a terminal's repeated press, or ``timeout``
    forwarding the signal it also got) would otherwise interrupt Python's shutdown: an
    "Exception ignored" traceback, or death by the signal in the middle of the exit.

    Parameters
    ----------
    message : the one line, e.g. ``"sqp-formation: run interrupted"``
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    print(message, file=sys.stderr)
    return 130


class ReportedInterrupt(KeyboardInterrupt):
    """A Ctrl-C whose one line ``interrupted`` has already printed (with what was kept):
    the command line ends with status 130 and prints nothing more."""


def ignore_interrupts() -> None:
    """In a worker process: leave Ctrl-C to the process that started it.

    A terminal's Ctrl-C reaches the whole process group; a worker that died of it would
    print its traceback, and a pool would take its death for a failed task. A worker is
    started with SIGINT held (``sqp_formation.sigint.held`` in the starting thread: a forked
    or spawned child inherits the blocked signal across fork and exec, so a press during
    its start, a spawned interpreter's imports, waits). Here it ignores SIGINT and unblocks
    it, which drops a press held since. (A forkserver's children inherit the server's mask
    instead: held only if the server itself was started within the block.)
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


@contextmanager
def worker_pool(workers: int) -> Iterator["ProcessPoolExecutor"]:
    """A pool of ``workers`` processes whose workers leave Ctrl-C to this process.

    On leaving the block by an exception (Ctrl-C included) the workers are terminated at
    once and the tasks not started are cancelled: the pool does not wait for the running
    ones, whose results nobody will read. On a normal exit it waits for them.

    Collect results with ``submit`` and ``result``, not ``map``: ``map``'s iterator cancels
    its futures as it is closed, and Python 3.11's pool then fails to mark them broken
    (an ``InvalidStateError`` traceback from its manager thread).
    """
    from concurrent.futures import ProcessPoolExecutor  # not at import: the CLI's start-up

    class HeldPool(ProcessPoolExecutor):
        """Workers started with Ctrl-C held (``submit`` may start one)."""

        def submit(self, fn, /, *args, **kwargs):
            with sigint.held():  # see ignore_interrupts
                return super().submit(fn, *args, **kwargs)

    from multiprocessing import resource_tracker

    # started before Ctrl-C is held (starting it unblocks SIGINT in its caller), whatever
    # the start method, whose default must not be fixed here
    resource_tracker.ensure_running()
    pool = HeldPool(max_workers=workers, initializer=ignore_interrupts)
    try:
        yield pool
    except BaseException:
        stop_workers(pool)
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()


def stop_workers(pool: "ProcessPoolExecutor") -> None:
    """Terminate ``pool``'s worker processes now (``terminate_workers`` from Python 3.14;
    before it the executor keeps them in ``_processes``)."""
    terminate = getattr(pool, "terminate_workers", None)
    if terminate is not None:
        terminate()
        return
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        process.terminate()
