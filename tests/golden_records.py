"""Golden records of the control step: every QP handed to the solver and every StepResult.

``record(case)`` runs one of ``CASES`` for ``STEPS`` control steps in closed loop and returns
flat arrays: for each solve, the QP values (P's and A's CSC data, q, l, u) as the back-end
received them, and for each robot step the fields of its ``StepResult``. A refactor of the
control step must reproduce them bit for bit (``tests/test_golden.py``);
``python -m tests.golden_records [CASE ...]`` rewrites the stored records (only for a change
that says, with numbers, why the closed loops move).

Bit-identity holds for one platform: numpy's SIMD math (``arctan2``, ``hypot``) and BLAS
differ in the last bits between CPUs and library versions. Each record stores the
``platform()`` it was made on, less AVX-512: records are always made with numpy's AVX-512
loops off (``without_avx512``; on a CPU with AVX-512 the command re-runs itself that way),
so a CPU with and one without AVX-512 reproduce the same bits. ``python -m
tests.golden_records --into DIR`` records afresh into DIR, as the test does. On any other
platform the test compares within a tolerance.
"""

import platform as _platform
from dataclasses import replace
from pathlib import Path

import numpy as np
import osqp
import scipy

from sims.scenario import load_scenario
from sims.simulator import simulate
from sqp_formation.controller import SQPController

STEPS = 40
DIRECTORY = Path(__file__).parent / "golden"
UNLAYERED = ["avoidance.safety_layer=false", "avoidance.safety_slide=false"]
CASES = {
    "obstacle": ("obstacle", {}),
    "swap4": ("swap4", {}),
    "swap4_full_N40": ("swap4", {"sharing": "full", "horizon": 40}),
    "pentagon": ("pentagon", {}),
    "circle8": ("circle", {"robots": 8}),
    # the other drivers and strategies (``SQPConfig.mode``, ``hold_check``)
    "swap4_converged": ("swap4", {"sqp": {"mode": "converged"}}),
    # without the safety layer (the defaults before it, with the hold check and without):
    # the records made before the layer became the default, unchanged
    "obstacle_hold_check": ("obstacle", {"settings": ["avoidance.safety_layer=false"]}),
    "swap4_unlayered": ("swap4", {"settings": [*UNLAYERED, "sqp.hold_check=false"]}),
}
STEP_FIELDS = ("command", "plan_states", "plan_inputs")
STEP_SCALARS = ("qp_iterations", "sqp_iterations", "recovered", "neighbours")


def _scenario(case: str):
    name, options = CASES[case]
    options = dict(options)
    scenario = load_scenario(name, robots=options.pop("robots", None))
    scenario = scenario.with_settings(options.pop("settings", []))
    sqp = options.pop("sqp", None)
    if sqp:
        c = scenario.controller
        scenario = replace(scenario, controller=replace(c, sqp=replace(c.sqp, **sqp)))
    scenario = scenario.with_overrides(**options) if options else scenario
    return replace(scenario, duration=STEPS * scenario.controller.mpc.dt)


def record(case: str) -> dict[str, np.ndarray]:
    """Run ``case`` for ``STEPS`` steps; the QPs solved and the step results, as arrays."""
    qps: dict[str, list] = {"P": [], "q": [], "A": [], "l": [], "u": [], "robot": []}
    steps: dict[str, list] = {name: [] for name in (*STEP_FIELDS, *STEP_SCALARS)}
    steps.update(status=[], fallback=[], violations=[], message=[])

    def factory(config, goal, robot_id):
        controller = SQPController(config, goal, robot_id)
        backend, solve = controller.backend, controller.backend.solve

        def recording_solve(*args, **kwargs):
            qp = backend.qp
            for key, value in (("P", qp.P.data), ("q", qp.q), ("A", qp.A.data)):
                qps[key].append(np.array(value, dtype=float))
            qps["l"].append(qp.l.copy())
            qps["u"].append(qp.u.copy())
            qps["robot"].append(robot_id)
            return solve(*args, **kwargs)

        backend.solve = recording_solve
        step = controller.step

        def recording_step(*args, **kwargs):
            result = step(*args, **kwargs)
            for name in STEP_FIELDS:
                steps[name].append(np.asarray(getattr(result, name), dtype=float).ravel())
            for name in STEP_SCALARS:
                steps[name].append(int(getattr(result, name)))
            steps["status"].append(result.status.value)
            steps["fallback"].append(result.fallback or "")
            steps["violations"].append(
                [result.violations.get(c, np.nan) for c in ("obstacle", "map", "robot")]
            )
            steps["message"].append(np.frombuffer(result.message.to_bytes(), dtype=np.uint8))
            return result

        controller.step = recording_step
        return controller

    simulate(_scenario(case), controller_factory=factory, stop_when_reached=False)
    out: dict[str, np.ndarray] = {}
    for key, values in {**qps, **steps}.items():
        if key in ("status", "fallback"):
            out[key] = np.array(values, dtype=str)
        elif key in ("robot", *STEP_SCALARS):
            out[key] = np.array(values, dtype=np.int64)
        elif key == "violations":
            out[key] = np.array(values, dtype=float)
        else:  # ragged: concatenated, with the lengths to split them again
            out[key] = np.concatenate(values) if values else np.zeros(0)
            out[key + "_sizes"] = np.array([v.size for v in values], dtype=np.int64)
    return out


def path(case: str) -> Path:
    """The stored record of ``case``."""
    return DIRECTORY / f"{case}.npz"


def platform() -> str:
    """The libraries and CPU whose last bits a record depends on (numpy dispatches its
    SIMD loops on the CPU's vector extensions at run time)."""
    cpu, flags = _platform.processor() or "unknown", set()
    try:
        with open("/proc/cpuinfo") as info:
            for line in info:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                elif line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    break
    except OSError:
        pass
    vector = ",".join(f for f in ("sse4_2", "avx2", "fma", "avx512f") if f in flags)
    return (
        f"numpy {np.__version__} scipy {scipy.__version__} osqp {osqp.__version__} "
        f"{_platform.machine()} {cpu} {vector}"
    )


AVX512 = ",avx512f"  # the last entry of ``platform()``'s vector extensions, when present


def emulable(recorded_on: str) -> bool:
    """Whether this machine reproduces a record made on ``recorded_on`` (a ``platform()``)
    with numpy's AVX-512 loops off: the same libraries and the same CPU model name (as
    /proc/cpuinfo gives it), with AVX-512 only here."""
    here = platform()
    return here.endswith(AVX512) and recorded_on == here[: -len(AVX512)]


def _numpy_cpu() -> tuple[dict, list]:
    """numpy's run-time CPU features (name -> usable) and its dispatch targets."""
    try:
        from numpy._core import _multiarray_umath as umath
    except ImportError:  # numpy < 2
        from numpy.core import _multiarray_umath as umath
    return umath.__cpu_features__, list(umath.__cpu_dispatch__)


def _avx512_targets() -> list[str]:
    """This numpy's AVX-512 dispatch targets (``X86_V4``, ``AVX512_ICL``, ... by version)."""
    return [t for t in _numpy_cpu()[1] if t.startswith("AVX512") or t == "X86_V4"]


def without_avx512() -> dict[str, str]:
    """The environment under which numpy, imported afresh, dispatches none of its AVX-512
    loops."""
    return {"NPY_DISABLE_CPU_FEATURES": " ".join(_avx512_targets())}


def avx512_dispatched() -> bool:
    """Whether this process's numpy may run its AVX-512 loops."""
    features = _numpy_cpu()[0]
    return any(features.get(t, False) for t in _avx512_targets())


def write(case: str, directory: Path, recorded_on: str) -> None:
    """Record ``case`` into ``directory`` (``path``'s file name), marked ``recorded_on``."""
    arrays = record(case)
    np.savez_compressed(directory / path(case).name, platform=np.array(recorded_on), **arrays)
    print(case, {k: v.shape for k, v in arrays.items() if not k.endswith("_sizes")})


if __name__ == "__main__":
    import argparse
    import os
    import sys

    parser = argparse.ArgumentParser(
        description="Rewrite the golden records (or write them elsewhere)."
    )
    parser.add_argument(
        "cases", nargs="*", help=f"cases to record (default all: {', '.join(CASES)})"
    )
    parser.add_argument("--into", type=Path, help="write the records here, not into tests/golden")
    args = parser.parse_args()
    unknown = sorted(set(args.cases) - set(CASES))
    if unknown:
        parser.error(f"unknown case(s): {', '.join(unknown)}")
    off = without_avx512()
    # record as a CPU without AVX-512 does (once: numpy may not honour the variable)
    if (
        avx512_dispatched()
        and os.environ.get("NPY_DISABLE_CPU_FEATURES") != off["NPY_DISABLE_CPU_FEATURES"]
    ):
        env = {**os.environ, **off}
        command = [sys.executable, "-m", "tests.golden_records", *sys.argv[1:]]
        os.execve(sys.executable, command, env)
    here = platform()
    off_here = here.endswith(AVX512) and not avx512_dispatched()
    recorded_on = here[: -len(AVX512)] if off_here else here
    into = args.into or DIRECTORY
    into.mkdir(exist_ok=True)
    for case in args.cases or CASES:  # the cases named, else all
        write(case, into, recorded_on)
