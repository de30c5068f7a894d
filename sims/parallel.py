"""The robots' controllers as one group, stepped in this process or in worker processes.

``simulate(..., workers=W)`` asks ``controller_group`` for its controllers. With ``W = 1``
they live in this process and are stepped one after another (``SerialControllers``). With
``W > 1`` the M robots are split into W contiguous groups and each group's controllers are
built and kept in one worker process (``WorkerControllers``): OSQP's solver objects cannot
be pickled, so a worker builds its controllers itself from (config, goal, robot id), with
the default factory or any factory that pickles (a module-level class or function). Each
step the simulator sends every worker the step k, its robots' states, the obstacles as they
are now and the messages sent at step k-1, and gets back their ``StepResult`` objects.

Why it is exact: at step k every controller reads only what it is given (its state, the
obstacles, the messages of step k-1; thesis Algorithm 1) and its own memory (plan, warm
start, goal, formation neighbours), which no other controller touches. Stepping the robots
of one step in any order, or at the same time in several processes, therefore makes the
same calls with the same arguments (pickling keeps every float bit for bit) and returns the
same results; the simulator keeps the one loop (events, formation, true model, noise) and
applies the commands as before. Only the measured times (``step_time``, ``solver_time``,
``phases``) differ.

Whatever the simulator does to a controller between steps (``set_goal``, ``set_formation``,
reading ``formation``) reaches the worker that owns it through ``RemoteController``, which
forwards any public attribute read or method call; so the simulator's code is the same for
both. What a factory keeps outside its controllers (a class attribute a test records into,
say) stays in the worker. The workers import the same libraries in the same environment as
the simulator's process.

The workers are started with ``spawn`` and talk to the simulator over pipes (nothing
listens on a port). They ignore Ctrl-C (the simulator stops them); they are always stopped
when the group is closed (``close``, or leaving its ``with`` block), by a request, then
``terminate`` and ``kill`` after timeouts. A worker that raises sends its exception back
and the simulator re-raises it (with the worker's traceback as a note); one that dies or
stops answering ends the run with a ``WorkerError``.
"""

import functools
import inspect
import multiprocessing
import pickle
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing import resource_tracker

import numpy as np

from sims.interrupts import ignore_interrupts
from sqp_formation import sigint
from sqp_formation.messages import MessageBatch
from sqp_formation.validation import integer

#: the longest wait for one reply of a worker (s); no control step of any controller comes
#: near it, so a worker that takes longer has hung and the run ends with a ``WorkerError``
REPLY_TIMEOUT_S = 600.0
#: how long a worker may take to exit once asked (s), before it is terminated, then killed
JOIN_TIMEOUT_S = 5.0
_POLL_S = 0.2  # a wait for a reply checks this often that the worker is still alive (s)


class WorkerError(RuntimeError):
    """A worker process died, did not answer in time, or raised an exception that could not
    be sent back (its type and message and the worker's traceback are in the text)."""


class ControllerGroup(Sequence):
    """The controllers of robots 0..M-1, indexable by robot id, stepped together.

    ``group[i]`` is robot i's controller (or its stand-in); ``step`` runs one synchronous
    control step of every active robot. Use as a context manager, or call ``close``.
    """

    def step(self, k: int, states: np.ndarray, obstacles, messages, active) -> list:
        """One control step of every active robot.

        Parameters
        ----------
        k : the control step
        states : (M, nx) measured states
        obstacles : the obstacles as they are now (``Obstacle`` objects)
        messages : the messages sent at step k-1
        active : (M,) bool, robots still in the run

        Returns
        -------
        list of M: robot i's ``StepResult``, or None where ``active[i]`` is false
        """
        raise NotImplementedError

    def close(self) -> None:
        """Release the controllers (stop the workers, if any)."""

    def __enter__(self) -> "ControllerGroup":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class SerialControllers(ControllerGroup):
    """The controllers in this process, stepped one after another in robot order.

    Parameters
    ----------
    config : the ``ControllerConfig`` every controller is built with
    goals : (M, nx) initial goals
    factory : ``factory(config, goal, robot_id) -> controller``
    """

    def __init__(self, config, goals: np.ndarray, factory: Callable):
        self._controllers = [factory(config, goal, i) for i, goal in enumerate(goals)]

    def __getitem__(self, i):
        return self._controllers[i]

    def __len__(self) -> int:
        return len(self._controllers)

    def step(self, k: int, states: np.ndarray, obstacles, messages, active) -> list:
        """One control step of every active robot (see ``ControllerGroup.step``)."""
        return _step_all(self._controllers, k, states, obstacles, messages, active)


def _step_all(controllers: Sequence, k: int, states, obstacles, messages, active) -> list:
    """``controllers[j].step`` at step ``k`` with row j of ``states`` for every j with
    ``active[j]`` (None for the others), in order: the serial group's and a worker's step.
    The controllers share one ``MessageBatch`` of ``messages`` (stacked once for all)."""
    messages = MessageBatch(messages)
    return [
        ctl.step(states[j], obstacles, messages, k) if active[j] else None
        for j, ctl in enumerate(controllers)
    ]


class RemoteController:
    """The simulator's stand-in for one controller that lives in a worker process.

    Reading a public attribute asks the worker: a value comes back as a copy, a method as
    a function that calls it in the worker (``set_goal(goal)``, ``set_formation(...)``).
    Setting an attribute is refused: it would change the stand-in only.

    Parameters
    ----------
    group : the ``WorkerControllers`` that owns the worker
    robot : the robot id
    """

    def __init__(self, group: "WorkerControllers", robot: int):
        object.__setattr__(self, "_group", group)
        object.__setattr__(self, "_robot", robot)

    def __getattr__(self, name: str):
        if name.startswith("_"):  # private names and copy and pickle probes stay here
            raise AttributeError(name)
        return self._group.attribute(self._robot, name)

    def __setattr__(self, name: str, value) -> None:
        raise AttributeError(
            f"robot {self._robot}'s controller lives in a worker process; "
            f"call one of its methods instead of setting {name!r}"
        )

    def __repr__(self) -> str:
        return f"RemoteController(robot={self._robot})"


@dataclass
class _Worker:
    """One worker process, the pipe to it and the robots it holds (``first``..``last``)."""

    index: int
    first: int
    last: int
    process: multiprocessing.process.BaseProcess
    conn: object
    pending: bool = False  # a request was sent and its reply not yet read

    def __str__(self) -> str:
        return f"simulator worker {self.index} (robots {self.first}..{self.last})"


class WorkerControllers(ControllerGroup):
    """The controllers in W worker processes, one contiguous group of robots each.

    Parameters
    ----------
    config : the ``ControllerConfig`` every controller is built with
    goals : (M, nx) initial goals
    factory : ``factory(config, goal, robot_id) -> controller``; it must pickle (a
        module-level class or function), as the workers build their controllers themselves
    workers : worker processes W >= 2; at most M are started (one robot each at least)
    reply_timeout_s : the longest wait for one reply (s)

    Raises
    ------
    ValueError : ``factory`` does not pickle
    WorkerError : a worker could not be started or could not build its controllers (an
        exception of the factory is re-raised as it is)
    """

    def __init__(
        self,
        config,
        goals: np.ndarray,
        factory: Callable,
        workers: int,
        reply_timeout_s: float = REPLY_TIMEOUT_S,
    ):
        try:
            pickle.dumps(factory)
        except (pickle.PicklingError, AttributeError, TypeError) as err:
            raise ValueError(
                f"controller_factory: with workers > 1 every worker builds its own "
                f"controllers, so the factory must pickle (the default, or a class or "
                f"function defined at the top of a module); {factory!r} does not ({err})"
            ) from None
        goals = np.asarray(goals, dtype=float)
        self._timeout = reply_timeout_s
        self._workers: list[_Worker] = []
        self._owner = np.zeros(len(goals), dtype=int)  # robot id -> index of its worker
        self._stand_ins = [RemoteController(self, i) for i in range(len(goals))]
        context = multiprocessing.get_context("spawn")
        # started before Ctrl-C is held below: starting it unblocks SIGINT in this thread
        resource_tracker.ensure_running()
        groups = np.array_split(np.arange(len(goals)), min(workers, len(goals)))
        try:
            for w, robots in enumerate(groups):
                first, last = int(robots[0]), int(robots[-1])
                conn, child = context.Pipe()
                process = context.Process(
                    target=_serve,
                    args=(child, config, goals[first : last + 1], first, factory),
                    name=f"sqp-formation-worker-{w}",
                    daemon=True,
                )
                with sigint.held():  # a Ctrl-C waits until the worker is known and deaf
                    process.start()
                    self._workers.append(_Worker(w, first, last, process, conn, pending=True))
                child.close()
                self._owner[first : last + 1] = w
            for worker in self._workers:
                self._receive(worker, "building its controllers")
        except BaseException:
            self.close()
            raise

    def __getitem__(self, i):
        return self._stand_ins[i]

    def __len__(self) -> int:
        return len(self._stand_ins)

    def step(self, k: int, states: np.ndarray, obstacles, messages, active) -> list:
        """One control step of every active robot, the workers at the same time (see
        ``ControllerGroup.step``)."""
        if not self._workers:
            raise WorkerError("the worker processes have been closed")
        obstacles, messages = list(obstacles), list(messages)
        for worker in self._workers:
            rows = slice(worker.first, worker.last + 1)
            self._send(worker, ("step", k, states[rows], obstacles, messages, active[rows]))
        results: list = []
        for worker in self._workers:
            results.extend(self._receive(worker, f"step {k}")[1])
        return results

    def call(self, robot: int, name: str, *args, **kwargs):
        """Call method ``name`` of robot ``robot``'s controller in its worker with ``args``
        and ``kwargs``; its return value (a copy)."""
        worker = self._worker_of(robot)
        self._send(worker, ("call", robot, name, args, kwargs))
        return self._receive(worker, f"calling robot {robot}'s {name}")[1]

    def attribute(self, robot: int, name: str):
        """Attribute ``name`` of robot ``robot``'s controller: a copy of its value, or for a
        method a function that calls it in the worker (``call``)."""
        worker = self._worker_of(robot)
        self._send(worker, ("getattr", robot, name))
        kind, value = self._receive(worker, f"reading robot {robot}'s {name}")
        return functools.partial(self.call, robot, name) if kind == "method" else value

    def close(self) -> None:
        """Stop every worker: ask it to exit (terminate one still busy), wait up to
        ``JOIN_TIMEOUT_S``, then terminate and kill what is left. Safe to call twice."""
        for worker in self._workers:
            if worker.process.is_alive() and not worker.pending:
                try:
                    worker.conn.send(("close",))
                except OSError:
                    pass  # it went already
            elif worker.process.is_alive():
                worker.process.terminate()  # busy with a request nobody will read
        deadline = time.monotonic() + JOIN_TIMEOUT_S
        for worker in self._workers:
            worker.process.join(max(0.0, deadline - time.monotonic()))
        for stop in ("terminate", "kill"):
            for worker in self._workers:
                if worker.process.is_alive():
                    getattr(worker.process, stop)()
                    worker.process.join(JOIN_TIMEOUT_S)
        for worker in self._workers:
            worker.conn.close()
            if not worker.process.is_alive():
                worker.process.close()
        self._workers = []

    def _worker_of(self, robot: int) -> _Worker:
        if not self._workers:
            raise WorkerError("the worker processes have been closed")
        return self._workers[self._owner[robot]]

    def _send(self, worker: _Worker, request: tuple) -> None:
        try:
            worker.conn.send(request)
        except OSError as err:
            raise WorkerError(f"{worker} cannot be reached: {err}") from None
        worker.pending = True

    def _receive(self, worker: _Worker, doing: str) -> tuple:
        """The reply ``(kind, value)`` of ``worker`` to its pending request; an exception
        it reports is raised here, as are its death and a timeout (``WorkerError``)."""
        deadline = time.monotonic() + self._timeout
        try:
            while not worker.conn.poll(_POLL_S):  # True also when the pipe's far end closed
                if not worker.process.is_alive() and not worker.conn.poll(0):
                    raise EOFError
                if time.monotonic() > deadline:
                    raise WorkerError(
                        f"{worker} did not answer in {self._timeout:g} s while {doing}"
                    )
            kind, value = worker.conn.recv()
        except (EOFError, OSError):
            worker.process.join(JOIN_TIMEOUT_S)
            raise WorkerError(
                f"{worker} exited with code {worker.process.exitcode} while {doing} "
                "(its error, if any, is on stderr)"
            ) from None
        worker.pending = False
        if kind == "error":
            error, summary, text = value
            where = f"raised in {worker} while {doing}"
            if error is None:
                error = WorkerError(f"{summary} ({where})")
            error.add_note(f"{where}; its traceback:\n{text}")
            raise error
        return kind, value


def controller_group(config, goals: np.ndarray, factory: Callable, workers: int = 1):
    """The controllers of a run: in this process (``workers`` 1) or in worker processes.

    Parameters
    ----------
    config : the ``ControllerConfig`` every controller is built with
    goals : (M, nx) initial goals
    factory : ``factory(config, goal, robot_id) -> controller``
    workers : 1, or W > 1 worker processes (``WorkerControllers``)

    Returns
    -------
    a ``ControllerGroup`` (``SerialControllers`` or ``WorkerControllers``)

    Raises
    ------
    ConfigError : ``workers`` is not an integer >= 1
    """
    workers = integer("workers", workers, minimum=1)
    if workers == 1:
        return SerialControllers(config, goals, factory)
    return WorkerControllers(config, goals, factory, workers)


# -- the worker process ------------------------------------------------------------------
def _serve(conn, config, goals: np.ndarray, first: int, factory: Callable) -> None:
    """A worker's life: build the controllers of robots ``first``.. (one per row of
    ``goals``), then answer requests until asked to close or the simulator is gone."""
    ignore_interrupts()  # Ctrl-C is the simulator's to handle
    try:
        try:
            controllers = [factory(config, goal, first + j) for j, goal in enumerate(goals)]
            _reply(conn, ("ok", None))
        except Exception as err:
            _reply(conn, _error_reply(err))
            return
        while True:
            request = conn.recv()
            if request[0] == "close":
                return
            try:
                reply = _handle(controllers, first, request)
            except Exception as err:
                reply = _error_reply(err)
            _reply(conn, reply)
    except (EOFError, OSError):
        pass  # the simulator has gone: nothing to answer
    finally:
        conn.close()


def _handle(controllers: list, first: int, request: tuple) -> tuple:
    """Carry out one request; the reply ``(kind, value)``."""
    kind = request[0]
    if kind == "step":
        _, k, states, obstacles, messages, active = request
        return "ok", _step_all(controllers, k, states, obstacles, messages, active)
    if kind == "call":
        _, robot, name, args, kwargs = request
        return "ok", getattr(controllers[robot - first], name)(*args, **kwargs)
    if kind == "getattr":
        _, robot, name = request
        value = getattr(controllers[robot - first], name)
        return ("method", None) if inspect.isroutine(value) else ("ok", value)
    raise ValueError(f"unknown request {kind!r}")


def _reply(conn, reply: tuple) -> None:
    """Send ``reply``; one that does not pickle is sent as the error it raised."""
    try:
        conn.send(reply)  # pickled whole before anything is written
    except (pickle.PicklingError, AttributeError, TypeError) as err:
        conn.send(_error_reply(err))


def _error_reply(err: Exception) -> tuple:
    """The reply for an exception: the exception itself when it survives pickling (else
    None), a one-line summary and the worker's traceback as text."""
    summary = f"{type(err).__name__}: {err}"
    text = "".join(traceback.format_exception(err)).rstrip()
    try:
        pickle.loads(pickle.dumps(err))
    except Exception:
        return "error", (None, summary, text)
    return "error", (err, summary, text)
