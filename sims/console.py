"""The ``sqp-formation`` console script: ``sims.cli.main``, with a Ctrl-C during start-up.

Importing the CLI (numpy, scipy.sparse, OSQP) takes a few tenths of a second, more on a
busy machine; a Ctrl-C then would end in a traceback from the middle of an import, before
``sims.cli.main`` can catch it. Here it ends as it does later: one line, exit status 130.

SIGINT is blocked while the CLI is imported, so the threads that the libraries start then
(OpenBLAS's pool, at numpy's import) inherit the block and never take a Ctrl-C; the threads
the commands start later (Zenoh's, cflib's, the agents' timers) are started with it blocked
too (``sqp_formation.sigint``). The terminal's SIGINT then goes to the main thread, which
holds it while OSQP solves (``sqp_formation.sigint.held``); a press taken by another
thread would meet OSQP's own handler, which loses one that comes after its last check in
a solve. (Not ``sigint.held`` itself: importing ``sqp_formation`` imports numpy.)
``python -m sims.console`` takes the same path (``launch`` starts its world and agents so);
``python -m sims.cli`` does not.
"""

import signal
import sys


def main() -> int:
    """Run ``sims.cli.main``; a Ctrl-C while it is imported ends with one line and 130."""
    try:
        before = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            from sims.cli import main as run
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, before)  # a press meanwhile: raised here
    except KeyboardInterrupt:
        from sims.interrupts import interrupted

        return interrupted("sqp-formation: interrupted while starting")
    return run()


if __name__ == "__main__":  # ``python -m sims.console``: how ``launch`` starts its processes
    sys.exit(main())
