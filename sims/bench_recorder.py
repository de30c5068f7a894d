"""Run a revision's own ``bench`` and keep every closed loop's step times.

``bench --against REV`` runs this file as a script (by its path, not as a module of this
package) once per side, with the side's tree first on ``sys.path``::

    python bench_recorder.py TREE RAW.json BENCH-ARGS...

It wraps ``sims.simulator.simulate`` of that tree (and the name ``sims.bench`` imported),
runs that tree's ``python -m sims.cli bench BENCH-ARGS...`` in this process, and writes
each run's robot-step times to RAW.json: ``{"runs": [{"scenario", "robots", "horizon",
"step", "solver", "fingerprint"}, ...]}`` (s, in the order the run stepped them; the
fingerprint is a hash of the run's true states, equal for runs of one closed loop). The
revision's bench itself is unchanged, so it measures what it measures; only the per-run
times it pools are kept, so that the per-step minimum (``sims.bench``) can be taken for a
revision from before bench had it. A run whose log lacks what is read here (an older
``RunLog``) is left out, and the comparison then has no per-step minimum for it.

It imports nothing from this package: in the child, ``sims`` is the revision's. (Only the
standard library is imported while this file's directory is still first on the path.)
"""

import hashlib
import json
import runpy
import sys
from pathlib import Path


def _run_record(scenario, log) -> dict:
    """One run's setting, robot-step times (s) and fingerprint; raises where the
    revision's scenario or ``RunLog`` lack a field."""
    step = [float(t) for t in log.step_time.ravel()]
    solver = [float(t) for t in log.solver_time.ravel()]
    if len(step) != len(solver):
        raise ValueError("step and solver times differ in length")
    return {
        "scenario": scenario.name,
        "robots": len(scenario.robots),
        "horizon": int(scenario.controller.mpc.horizon),
        "step": step,
        "solver": solver,
        "fingerprint": hashlib.sha256(log.states.tobytes()).hexdigest(),
    }


def main(argv: list[str]) -> int:
    """Run the tree's ``bench`` with ``argv[2:]``, record its runs into ``argv[1]``.

    Parameters
    ----------
    argv : the tree (its root directory), the path of the JSON to write, then ``bench``'s
        arguments

    Returns
    -------
    The exit status of the tree's ``bench``.
    """
    tree, raw, bench_args = argv[0], Path(argv[1]), argv[2:]
    sys.path[0] = tree  # the tree's packages, not this file's directory
    import sims.simulator

    original = sims.simulator.simulate
    runs = []

    def recorded(scenario, *args, **kwargs):
        log = original(scenario, *args, **kwargs)
        try:
            runs.append(_run_record(scenario, log))
        except Exception:  # an older log: no per-step minimum for it, the same bench
            pass
        return log

    sims.simulator.simulate = recorded
    import sims.bench

    if hasattr(sims.bench, "simulate"):  # bench imported the name itself
        sims.bench.simulate = recorded
    sys.argv = ["sims.cli", "bench", *bench_args]
    code = 0
    try:
        runpy.run_module("sims.cli", run_name="__main__", alter_sys=True)
    except SystemExit as done:
        if isinstance(done.code, int) or done.code is None:
            code = done.code or 0
        else:  # sys.exit("message"): the message on stderr, as Python itself does
            print(done.code, file=sys.stderr)
            code = 1
    finally:
        raw.write_text(json.dumps({"runs": runs}))
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
