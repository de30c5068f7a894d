"""How a command ends on Ctrl-C: one line on stderr and exit status 130."""

import signal
import sys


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
