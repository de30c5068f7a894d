"""Run a sweep: trials in parallel processes (or on a Dask cluster), one CSV row each.

Each finished trial is appended to the results file at once (and flushed), so a sweep
that is killed loses at most the trials that were running; started again with the same
results file it runs only what is missing. A trial that raises is recorded as a row with
``status = error`` and the error text, and is not rerun unless asked (``retry_failed``).
"""

import csv
import io
import math
import os
import platform
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, wait
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from sims.interrupts import worker_pool
from sims.metrics import CLASS_KEYS, CONSTRAINT_CLASSES
from sims.output_dirs import file_in_the_way
from sims.sweep_spec import Sweep, Trial, load_trial_scenario, parse_method
from sqp_formation.errors import ConfigError

STALL_TIMEOUT_S = 20.0  # an unreached trial (no formation) ends this long without progress

#: the results file's columns and their types (the report reads them back with these)
COLUMN_TYPES: dict[str, type] = {
    "trial_id": str,
    "scenario": str,
    "method": str,
    "horizon": int,
    "noise": int,
    "seed": int,
    "settings": str,
    "loss": float,
    "delay": float,
    "status": str,
    "error": str,
    "reached": bool,
    "travel_time_s": float,
    "mean_path_length_m": float,
    "energy": float,
    "step_time_mean_ms": float,
    "step_time_median_ms": float,
    "step_time_p95_ms": float,
    "solver_time_mean_ms": float,
    "collisions": int,
    "safety_intrusions": int,
    "min_separation_m": float,
    "fallbacks": int,
    "deadlock": bool,
    "stalled_at_s": float,
    "shared_packages": int,
    "message_bytes": int,
    "robots": int,
    "steps": int,
    "formation_rms_error_m": float,
    "worst_violation_mm": float,
    "infeasible_qps": int,
    **{
        f"{name}_{key}": int if key == "slack_steps" else float
        for name in CONSTRAINT_CLASSES
        for key in CLASS_KEYS
        if name != "speed" or key.startswith("violation")
    },
    "wall_time_s": float,
    "worker": str,
}
COLUMNS = tuple(COLUMN_TYPES)
#: what identifies a trial (with ``settings``, which is empty in a sweep without ``set``)
KEY_COLUMNS = ("trial_id", "scenario", "method", "horizon", "noise", "seed")


def run_trial(trial: Trial) -> dict:
    """Simulate one trial; its row for the results file. Never raises: a failure is a row
    with ``status = error``."""
    t0 = time.perf_counter()
    row = {**_key(trial), "worker": f"{platform.node()}:{os.getpid()}"}
    try:
        row.update(_simulate(trial))
        row["status"] = "ok"
    except Exception as err:  # recorded, not lost: the sweep goes on
        row["status"] = "error"
        row["error"] = _one_line(err)
    row["wall_time_s"] = round(time.perf_counter() - t0, 3)
    return row


def _simulate(trial: Trial) -> dict:
    from sims.metrics import flat_constraint_metrics, run_metrics
    from sims.noise import ProcessNoise
    from sims.simulator import simulate

    method = parse_method(trial.method)
    scenario = load_trial_scenario(trial.scenario, trial.seed).with_settings(trial.assignments)
    factory = None
    if method.controller == "bvc":
        from sqp_formation.bvc import BVCController

        factory = BVCController
    else:
        scenario = scenario.with_overrides(
            horizon=trial.horizon, sharing=method.sharing, rate=method.rate, stride=method.stride
        )
    noise = ProcessNoise(trial.noise, trial.seed)
    if trial.asynchronous:  # the runtime's semantics on its virtual clock (run --async)
        from sims.world import run_virtual
        from sqp_formation.runtime.faults import FaultConfig

        faults = FaultConfig(loss=trial.loss, delay=trial.delay / 1e3, seed=trial.seed)
        m, _, _ = run_virtual(scenario, faults, seed=trial.seed, noise=noise, factory=factory)
    else:
        log = simulate(
            scenario,
            controller_factory=factory,
            noise=noise,
            # a formation drifts around its slots while it settles: the summed goal distance
            # is no measure of progress there (pentagon, full sharing, N = 40 stood 20 s
            # without gaining 0.1 m, then reached at 41 s), so formations run their duration
            stall_timeout_s=None if scenario.formation is not None else STALL_TIMEOUT_S,
        )
        m = run_metrics(log, scenario.controller.mpc.input_weight)
    step, solver = m["step_time_ms"], m["solver_time_ms"]
    return {
        "reached": m["reached"],
        "travel_time_s": m["travel_time_s"],
        "mean_path_length_m": m["mean_path_length_m"],
        "energy": m["energy"],
        "step_time_mean_ms": step["mean"],
        "step_time_median_ms": step["median"],
        "step_time_p95_ms": step["p95"],
        "solver_time_mean_ms": solver["mean"],
        "collisions": m["collisions"],
        "safety_intrusions": m["safety_intrusions"],
        "min_separation_m": m["min_separation_m"],
        "fallbacks": m["fallbacks"],
        "deadlock": m["deadlock"],
        "stalled_at_s": m["stalled_at_s"],
        "shared_packages": m["shared_packages"] if method.controller == "qp" else 0,
        "message_bytes": m["message_bytes"] if method.controller == "qp" else 0,
        "robots": m["robots"],
        "steps": m["steps"],
        "formation_rms_error_m": m.get("formation_rms_error_m"),
        **flat_constraint_metrics(m),
    }


def _key(trial: Trial) -> dict:
    return {**asdict(trial), "trial_id": trial.trial_id, "settings": trial.settings_text}


def _one_line(err: BaseException) -> str:
    where = traceback.extract_tb(err.__traceback__)[-1] if err.__traceback__ else None
    at = f" (at {Path(where.filename).name}:{where.lineno})" if where else ""
    return f"{type(err).__name__}: {err}{at}".replace("\n", " ")


MAX_JOINED_LINES = 8
"""Physical lines one row may span (a quoted value with line breaks) before its first line
counts as torn (``ResultsFile``)."""


class ResultsFile:
    """The CSV a sweep appends to; knows which trials it already holds.

    A row torn by a kill (the file's unfinished last line) is cut off, and a line that is
    not a whole row of ours (an unclosed quote, another number of fields: a hand edit or a
    copy that went wrong) is dropped with a warning on stderr, so the rows after it stay
    readable; the trials of dropped rows run again.
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        self.done: dict[str, str] = {}  # trial_id -> status of its last row
        if self.path.is_dir():
            raise ConfigError("results", f"{self.path} is a directory: give a file name")
        try:
            if self.path.exists() and self.path.stat().st_size > 0:
                self._repair_and_read()
            else:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                with self.path.open("w", newline="") as f:
                    csv.DictWriter(f, COLUMNS).writeheader()
        except OSError as err:  # e.g. a parent that is a file, a place that is not writable
            blocker = file_in_the_way(self.path)
            why = f"{blocker} is a file, not a directory" if blocker else err.strerror or err
            raise ConfigError("results", f"{self.path}: {why}") from None

    def _repair_and_read(self) -> None:
        data = self.path.read_bytes()
        # the file must be one of ours before anything in it is changed
        first_line = data.split(b"\n", 1)[0]  # a row torn mid-character must not count
        try:
            header = next(csv.reader(io.StringIO(first_line.decode("utf-8"))), [])
        except UnicodeDecodeError:
            raise ConfigError(
                "results", f"{self.path} is not UTF-8 text (not a results file of ours)"
            ) from None
        except csv.Error:
            header = []
        if tuple(header) != COLUMNS or b"\n" not in data:  # no complete header of ours
            raise ConfigError(
                "results",
                f"{self.path} has other columns than this version writes; give a new results file",
            )
        if not data.endswith(b"\n"):  # killed in the middle of a row: drop the fragment
            cut = data.rfind(b"\n") + 1
            with self.path.open("r+b") as f:
                f.truncate(cut)
            data = data[:cut]
        raw = data.splitlines(keepends=True)  # at \n, \r\n and \r only
        rows, torn = _whole_rows([line.decode("utf-8", errors="replace") for line in raw[1:]])
        if torn:
            self._drop_lines(raw, [1 + i for i in torn])
        for row in rows:
            record = dict(zip(COLUMNS, row, strict=True))
            if record["status"] in ("ok", "error"):
                self.done[record["trial_id"]] = record["status"]

    def _drop_lines(self, lines: list[bytes], torn: list[int]) -> None:
        """Rewrite the file without the lines ``torn`` (0-based, the header is line 0; the
        other lines byte for byte), through a temporary file beside it (a kill leaves the
        old file or the new one)."""
        dropped = set(torn)
        temporary = self.path.with_name(f".{self.path.name}.repair")
        temporary.write_bytes(b"".join(line for i, line in enumerate(lines) if i not in dropped))
        os.replace(temporary, self.path)
        shown = ", ".join(str(i + 1) for i in torn[:5]) + (", ..." if len(torn) > 5 else "")
        print(
            f"sqp-formation: warning: results: dropped {len(torn)} line(s) of {self.path} "
            f"that are not whole rows (line {shown}); their trials run again",
            file=sys.stderr,
        )

    def append(self, row: dict) -> None:
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, COLUMNS).writerow({k: _cell(row.get(k)) for k in COLUMNS})
            f.flush()
        self.done[row["trial_id"]] = row["status"]


def _whole_rows(lines: list[str]) -> tuple[list[list[str]], list[int]]:
    """The rows (each ``len(COLUMNS)`` fields) of the results' ``lines`` after the header,
    and the indices of the lines that are not part of a whole row.

    A row is one line, or up to ``MAX_JOINED_LINES`` when a quoted value holds line
    breaks. A line that starts no whole row (an unclosed quote, a wrong number of fields)
    is torn, and reading goes on at the next line: an unclosed quote must not swallow the
    rows after it, as a plain CSV reader lets it.
    """
    rows, torn = [], []
    i = 0
    while i < len(lines):
        for j in range(i + 1, min(i + MAX_JOINED_LINES, len(lines)) + 1):
            try:
                parsed = list(csv.reader(lines[i:j], strict=True))
            except csv.Error:  # an open quote: the row may go on in the next line
                continue
            if len(parsed) == 1 and len(parsed[0]) == len(COLUMNS):
                rows.append(parsed[0])
                i = j
                break
            if len(parsed) != 1 or not parsed[0]:
                break
        else:
            j = None
        if j is None or i < j:  # no whole row starts at line i
            if lines[i].strip():
                torn.append(i)
            i += 1
    return rows, torn


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):  # NaN (e.g. the mean of no steps) is a missing value
        return f"{value:.6g}" if math.isfinite(value) else ""
    return str(value)


@dataclass(frozen=True)
class SweepOutcome:
    """What one invocation did."""

    total: int  # trials in the sweep
    skipped: int  # already in the results file
    ran: int  # run now
    failed: int  # of those, recorded with an error
    wall_time_s: float


def pending_trials(sweep: Sweep, results: ResultsFile, retry_failed: bool = False) -> list:
    """The sweep's trials that the results file does not hold yet, in a fixed shuffled
    order: cheap and expensive cells mix, so the ETA is honest from the start and no
    worker is left with only the slow cells at the end."""
    redo = {"error"} if retry_failed else set()
    todo = [
        t
        for t in sweep.trials()
        if t.trial_id not in results.done or results.done[t.trial_id] in redo
    ]
    order = np.random.default_rng(0).permutation(len(todo))
    return [todo[i] for i in order]


def check_runner(workers: int | None, scheduler: str | None, prefix: str = "") -> None:
    """Refuse, as a ``ConfigError`` naming the option, ``workers`` below 1, ``workers``
    with ``scheduler`` and a ``scheduler`` that is no address (``run_sweep``'s arguments).

    Parameters
    ----------
    workers, scheduler : the ``--workers`` and ``--scheduler`` options (None: not given)
    prefix : put before the option's name in the error: ``"--"`` where a command names
        its options so (``tune``), ``""`` elsewhere (``sweep``)
    """
    if workers is not None and workers < 1:
        raise ConfigError(f"{prefix}workers", f"must be >= 1, got {workers}")
    if workers is not None and scheduler is not None:
        raise ConfigError(f"{prefix}workers", "--workers and --scheduler contradict each other")
    if scheduler is not None and "://" not in scheduler:
        raise ConfigError(
            f"{prefix}scheduler", f"expected an address like tcp://HOST:PORT, got {scheduler!r}"
        )


def run_sweep(
    sweep: Sweep,
    results_path: Path,
    workers: int | None = None,
    scheduler: str | None = None,
    retry_failed: bool = False,
    progress: bool = True,
) -> SweepOutcome:
    """Run the trials of ``sweep`` that ``results_path`` does not hold yet.

    Parameters
    ----------
    workers : local worker processes (default: the number of CPUs); ignored with a scheduler
    scheduler : address of a Dask distributed scheduler (``tcp://HOST:PORT``) to run on
    """
    t0 = time.perf_counter()
    results = ResultsFile(results_path)
    todo = pending_trials(sweep, results, retry_failed)
    total = len(sweep.trials())
    bar = Progress(len(todo), total - len(todo), enabled=progress)
    failed = ran = 0
    runner = _dask_rows if scheduler else _local_rows
    target = scheduler if scheduler else (workers or os.cpu_count() or 1)
    try:
        for row in runner(todo, target):
            results.append(row)
            ran += 1
            failed += row["status"] != "ok"
            bar.update(failed)
    finally:
        bar.close()
    return SweepOutcome(total, total - len(todo), ran, failed, time.perf_counter() - t0)


def _local_rows(trials: list[Trial], workers: int) -> Iterator[dict]:
    """The rows of ``trials`` as they finish, run by ``workers`` local processes.

    On Ctrl-C (or a reader that stops) the workers are terminated at once: the trials they
    were running are not recorded, so a resume runs them, and none is taken for a failed
    trial because its worker died (``sims.interrupts.worker_pool``).
    """
    if not trials:
        return
    if workers == 1:  # in this process: simplest to debug and profile
        for trial in trials:
            yield run_trial(trial)
        return
    with worker_pool(workers) as pool:
        yield from _as_finished(pool.submit, trials, workers)


def _as_finished(
    submit: Callable, trials: Iterable[Trial], window: int, wait_any: Callable | None = None
) -> Iterator[dict]:
    """Keep ``2 * window`` trials in flight; yield each row as its trial finishes.

    ``wait_any(futures) -> finished`` blocks until at least one is done (default: that of
    ``concurrent.futures``).
    """
    wait_any = wait_any or (lambda fs: wait(fs, return_when=FIRST_COMPLETED)[0])
    queue = iter(trials)
    running = {}
    for trial in queue:
        running[submit(run_trial, trial)] = trial
        if len(running) >= 2 * window:
            break
    while running:
        for future in wait_any(list(running)):
            trial = running.pop(future)
            try:
                yield future.result()
            except Exception as err:  # the worker itself died: record the trial as failed
                yield {**_key(trial), "status": "error", "error": _one_line(err)}
            nxt = next(queue, None)
            if nxt is not None:
                running[submit(run_trial, nxt)] = nxt


def _dask_rows(trials: list[Trial], address: str) -> Iterator[dict]:
    try:
        from distributed import Client
        from distributed import wait as dask_wait
    except ImportError:
        raise ConfigError(
            "scheduler", "Dask is not installed: pip install 'sqp-formation[dask]'"
        ) from None
    if not trials:
        return
    try:
        client = Client(address, timeout="10s")
    except Exception as err:  # whatever answers there is not a Dask scheduler we can use
        raise ConfigError(
            "scheduler", f"cannot reach a Dask scheduler at {address}: {_one_line(err)}"
        ) from None
    with client:
        workers = max(1, sum(client.nthreads().values()))
        yield from _as_finished(
            lambda f, t: client.submit(f, t, pure=False),
            trials,
            workers,
            wait_any=lambda fs: dask_wait(fs, return_when="FIRST_COMPLETED").done,
        )


class Progress:
    """A one-line progress bar with rate and ETA on stderr (a line per 10 % when not a
    terminal)."""

    def __init__(self, todo: int, skipped: int, enabled: bool = True, stream=None):
        self.todo, self.skipped, self.done = todo, skipped, 0
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = self.stream.isatty()
        self.t0 = time.perf_counter()
        self._next_report = 0.1
        if enabled:
            self.stream.write(
                f"sweep: {todo} trials to run, {skipped} already in the results file\n"
            )

    def update(self, failed: int) -> None:
        self.done += 1
        if not self.enabled:
            return
        frac = self.done / self.todo if self.todo else 1.0
        if not self.tty and frac < self._next_report and self.done < self.todo:
            return
        self._next_report = frac + 0.1
        elapsed = time.perf_counter() - self.t0
        eta = elapsed / self.done * (self.todo - self.done)
        bar = "#" * int(30 * frac)
        line = (
            f"[{bar:<30}] {self.done}/{self.todo} {100 * frac:3.0f}% "
            f"{self.done / elapsed:.2f} trials/s, ETA {_clock(eta)}, {failed} failed"
        )
        self.stream.write(("\r" + line) if self.tty else (line + "\n"))
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty and self.done:
            self.stream.write("\n")


def _clock(seconds: float) -> str:
    s = round(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"
