"""The ``sqp-formation`` console script: ``sims.cli.main``, with a Ctrl-C during start-up.

Importing the CLI (numpy, scipy.sparse, OSQP) takes a few tenths of a second, more on a
busy machine; a Ctrl-C then would end in a traceback from the middle of an import, before
``sims.cli.main`` can catch it. Here it ends as it does later: one line, exit status 130.
"""


def main() -> int:
    """Run ``sims.cli.main``; a Ctrl-C while it is imported ends with one line and 130."""
    try:
        from sims.cli import main as run
    except KeyboardInterrupt:
        from sims.interrupts import interrupted

        return interrupted("sqp-formation: interrupted while starting")
    return run()
