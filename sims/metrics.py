"""Run metrics: the keys of the ``--json`` output (documented in the README)."""

import numpy as np

from sims.run_log import QP_CLASSES, RunLog

#: the true constraint classes of the per-class metrics (``constraint_metrics``)
CONSTRAINT_CLASSES = (*QP_CLASSES, "speed")
#: a robot-step "used slack" of a class when that class's summed slack exceeds this (m):
#: OSQP's tolerances (eps 1e-3) leave slack of a few micrometres in unconstrained steps
SLACK_USED_M = 1e-4
#: the per-class keys of ``constraint_metrics`` (also the sweep's columns, prefixed by
#: the class)
CLASS_KEYS = (
    "violation_max_mm",
    "violation_p95_mm",
    "slack_steps",
    "slack_sum_m",
    "multiplier_max",
    "multiplier_p99",
)


def summary_stats(values_s: np.ndarray) -> dict[str, float]:
    """Median, mean, p95, p99 and max of times given in seconds, reported in milliseconds
    (NaN for no values)."""
    v = 1e3 * np.asarray(values_s, dtype=float).ravel()
    if v.size == 0:
        return dict.fromkeys(("median", "mean", "p95", "p99", "max"), float("nan"))
    p95, p99 = np.percentile(v, [95, 99])
    return {
        "median": float(np.median(v)),
        "mean": float(np.mean(v)),
        "p95": float(p95),
        "p99": float(p99),
        "max": float(np.max(v)),
    }


def run_metrics(log: RunLog, input_weight) -> dict:
    """Metrics of one closed-loop run.

    Parameters
    ----------
    input_weight : diagonal of R (nu,), for the energy sum of u' R u (thesis §5.1)
    """
    pos = log.states[:, :, :2]  # (T+1, M, 2)
    steps = np.linalg.norm(np.diff(pos, axis=0), axis=2)  # (T, M)
    path = steps.sum(axis=0)
    R = np.asarray(input_weight, dtype=float)[: log.commands.shape[2]]
    if log.commands.shape[2] == 2:  # single integrator: speed weight on both components
        R = np.full(2, float(input_weight[0]))
    energy = float(np.einsum("tmi,i,tmi->", log.commands, R, log.commands))
    final_err = np.linalg.norm(pos[-1] - log.goals[:, :2], axis=1)
    out = {
        "scenario": log.name,
        "robots": log.n_robots,
        "steps": int(log.commands.shape[0]),
        "reached": log.reached_step is not None,
        "travel_time_s": float(log.times[log.reached_step])
        if log.reached_step is not None
        else None,
        "path_length_m": [float(p) for p in path],
        "mean_path_length_m": float(path.mean()),
        "energy": energy,
        "final_position_error_m": [float(e) for e in final_err],
        "solver": log.solver,
        "step_time_ms": summary_stats(log.step_time),
        "solver_time_ms": summary_stats(log.solver_time),
        "min_obstacle_clearance_m": None,
        "fallbacks": int(log.fallbacks.sum()),
    }
    out.update(separation_metrics(log))
    out.update(formation_metrics(log))
    out["shared_packages"] = int(log.shared_packages)
    out["message_bytes"] = int(log.message_bytes)
    out["deadlock"] = log.reached_step is None
    out["stalled_at_s"] = None if log.stalled_step is None else float(log.times[log.stalled_step])
    out["noise"] = int(log.noise_level)
    out["seed"] = int(log.seed)
    out.update(constraint_metrics(log))
    if log.obstacle_radii.size:
        d = np.linalg.norm(pos[:, :, None, :] - log.obstacle_centres[:, None, :, :], axis=3)
        gap = d - log.obstacle_radii[None, None, :] - log.robot_radius
        out["min_obstacle_clearance_m"] = float(gap.min())
    return out


#: (time sample, robot, robot) distances ``nearest_distances`` holds at once: its memory
#: stays bounded (about 120 MB of temporaries) however long the run and big the swarm
PAIR_CHUNK = 1 << 21


def nearest_distances(positions: np.ndarray, active: np.ndarray | None = None) -> np.ndarray:
    """Distance from every robot to its nearest other robot, at every time sample.

    Computed a block of time samples at a time, so that a long run of a big swarm needs
    O(PAIR_CHUNK) memory, not O(T M^2).

    Parameters
    ----------
    positions : (T, M, 2) robot positions (m)
    active : (T, M) bool, the robots in the run (None: all); a robot out of it is nobody's
        neighbour and has none (inf)

    Returns
    -------
    (T, M) distances (m); inf for a robot without a neighbour in the run
    """
    T, M = positions.shape[:2]
    out = np.empty((T, M))
    block = max(1, PAIR_CHUNK // max(M * M, 1))
    diagonal = np.arange(M)
    for t0 in range(0, T, block):
        p = positions[t0 : t0 + block]
        d = np.linalg.norm(p[:, :, None, :] - p[:, None, :, :], axis=3)
        d[:, diagonal, diagonal] = np.inf
        if active is not None:
            a = active[t0 : t0 + block]
            d[~a[:, :, None] | ~a[:, None, :]] = np.inf
        out[t0 : t0 + block] = d.min(axis=2)
    return out


def separation_metrics(log: RunLog, margin: float = 0.01) -> dict:
    """Inter-robot distances of a run.

    ``safety_intrusions`` counts robot-steps whose nearest neighbour is closer than
    2 r_safety - ``margin``; ``collisions`` those closer than 2 r_robot (bodies touching).
    """
    pos = log.states[:, :, :2]
    M = pos.shape[1]
    if M < 2:
        return {"min_separation_m": None, "safety_intrusions": 0, "collisions": 0}
    nearest = nearest_distances(pos, log.active)  # (T+1, M); a removed robot has left
    return {
        "min_separation_m": float(nearest.min()),
        "safety_intrusions": int(np.sum(nearest < 2 * log.safety_radius - margin)),
        "collisions": int(np.sum(nearest < 2 * log.robot_radius)),
    }


def summarise_runs(runs: list[dict]) -> dict:
    """Aggregate the metrics of Monte Carlo runs (same scenario, different seeds)."""

    def stats(key):
        values = [r[key] for r in runs if r[key] is not None]
        if not values:
            return {"mean": None, "sd": None, "min": None, "max": None}
        v = np.asarray(values, dtype=float)
        return {
            "mean": float(v.mean()),
            "sd": float(v.std()),
            "min": float(v.min()),
            "max": float(v.max()),
        }

    seps = [r["min_separation_m"] for r in runs if r["min_separation_m"] is not None]
    return {
        "runs": len(runs),
        "reached": sum(bool(r["reached"]) for r in runs),
        "collisions": sum(r["collisions"] for r in runs),
        "safety_intrusions": sum(r["safety_intrusions"] for r in runs),
        "fallbacks": sum(r["fallbacks"] for r in runs),
        "infeasible_qps": sum(r.get("infeasible_qps") or 0 for r in runs),
        "worst_violation_mm": max((r.get("worst_violation_mm") or 0.0) for r in runs),
        "deadlocks": sum(bool(r["deadlock"]) for r in runs),
        "mean_path_length_m": stats("mean_path_length_m"),
        "travel_time_s": stats("travel_time_s"),
        "energy": stats("energy"),
        "min_separation_m": min(seps) if seps else None,
    }


FORMED_TOLERANCE = 0.05  # relative edge error for "formed"
FORMED_HOLD_S = 2.0  # ... held this long


def edge_errors(log: RunLog) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per recorded time, the edges of the formation in force and their errors.

    Returns
    -------
    lengths : (T+1, E_max) actual edge lengths (m), NaN where there is no edge
    desired : (T+1, E_max) desired lengths (m), NaN likewise
    phase : (T+1,) index of the formation phase in force
    """
    T1 = log.times.size
    E = max((p.edges.shape[0] for p in log.formation), default=0)
    lengths = np.full((T1, E), np.nan)
    desired = np.full((T1, E), np.nan)
    phase = np.zeros(T1, dtype=int)
    starts = np.array([p.start for p in log.formation])
    for t in range(T1):
        f = int(np.searchsorted(starts, log.times[t] + 1e-9, side="right") - 1)
        phase[t] = f
        edges = log.formation[f].edges
        if edges.size:
            a, b = log.states[t, edges[:, 0], :2], log.states[t, edges[:, 1], :2]
            lengths[t, : len(edges)] = np.linalg.norm(a - b, axis=1)
            desired[t, : len(edges)] = log.formation[f].lengths
    return lengths, desired, phase


def formation_metrics(log: RunLog) -> dict:
    """Formation errors |d_ij - d_bar_ij| (keys documented in the README)."""
    if not log.formation:
        return {}
    lengths, desired, _ = edge_errors(log)
    err = np.abs(lengths - desired)
    rel = err / desired
    worst_rel = np.nanmax(np.where(np.isnan(rel), -np.inf, rel), axis=1)  # (T+1,)
    within = worst_rel <= FORMED_TOLERANCE
    hold = round(FORMED_HOLD_S / log.dt)
    formed = None
    run = 0
    for t in range(within.size):
        run = run + 1 if within[t] else 0
        if run > hold:
            formed = t - hold
            break
    out = {
        "formation_edges": int(log.formation[-1].edges.shape[0]),
        "time_to_form_s": None if formed is None else float(log.times[formed]),
        "formation_rms_error_m": None,
        "formation_max_error_m": None,
        "final_formation_max_error_m": float(np.nanmax(err[-1])) if err.shape[1] else 0.0,
        "final_formation_max_rel_error": float(np.nanmax(rel[-1])) if err.shape[1] else 0.0,
    }
    if formed is not None:
        e = err[formed:]
        e = e[~np.isnan(e)]
        out["formation_rms_error_m"] = float(np.sqrt(np.mean(e**2)))
        out["formation_max_error_m"] = float(e.max())
    return out


def true_violations(log: RunLog) -> dict[str, np.ndarray | None]:
    """Violation (m) of every true constraint class at every robot-step of a run.

    From the logged true states (and, for the speed, the applied commands): ``obstacle``
    max_k (r_k + r_safety - ||p - c_k||), ``robot`` 2 r_safety - (distance to the nearest
    other robot still in the run), ``map`` the distance outside the map box, ``formation``
    max over the robot's edges in force of |d_ij - d_bar_ij| - band, ``speed`` the applied
    speed above v_max; each clipped at 0.

    Parameters
    ----------
    log : the run; its ``active`` robots are the robot-steps counted

    Returns
    -------
    class -> (S,) violations (m) over the active robot-steps (states t = 0..T; commands
    t = 0..T-1 for the speed), or None when the run has no such constraint (no obstacle,
    one robot, no map, no formation band, v_max unknown).
    """
    pos = log.states[:, :, :2]  # (T+1, M, 2)
    T1, M = pos.shape[:2]
    active = np.ones((T1, M), bool) if log.active is None else np.asarray(log.active, bool)
    out: dict[str, np.ndarray | None] = dict.fromkeys(CONSTRAINT_CLASSES)
    if log.obstacle_radii.size:
        d = np.linalg.norm(pos[:, :, None, :] - log.obstacle_centres[:, None, :, :], axis=3)
        reach = log.obstacle_radii[None, None, :] + log.safety_radius
        out["obstacle"] = np.maximum((reach - d).max(axis=2), 0.0)[active]
    if M > 1:
        nearest = nearest_distances(pos, active)
        out["robot"] = np.maximum(2 * log.safety_radius - nearest, 0.0)[active]
    if log.map_bounds is not None:
        (xmin, xmax), (ymin, ymax) = log.map_bounds
        lo, hi = np.array([xmin, ymin]), np.array([xmax, ymax])
        excess = np.maximum(lo - pos, pos - hi).max(axis=2)
        out["map"] = np.maximum(excess, 0.0)[active]
    if log.formation_band is not None and log.formation:
        lengths, desired, phase = edge_errors(log)
        excess = np.abs(lengths - desired) - log.formation_band  # (T+1, E), NaN: no edge
        worst = np.zeros((T1, M))
        for t in range(T1):
            edges = log.formation[phase[t]].edges
            for e, (a, b) in enumerate(edges):
                if np.isfinite(excess[t, e]):
                    worst[t, a] = max(worst[t, a], excess[t, e])
                    worst[t, b] = max(worst[t, b], excess[t, e])
        out["formation"] = np.maximum(worst, 0.0)[active]
    if log.v_max is not None and log.commands.shape[0]:
        u = log.commands
        speed = np.linalg.norm(u, axis=2) if u.shape[2] == 2 else np.abs(u[:, :, 0])
        out["speed"] = np.maximum(speed - log.v_max, 0.0)[active[:-1][: u.shape[0]]]
    return out


def constraint_metrics(log: RunLog) -> dict:
    """Per-class violations of the true constraints, slack use and multipliers of a run.

    Parameters
    ----------
    log : the run (``true_violations`` for the violations; its ``slack``,
        ``multipliers`` and ``infeasible_qps`` for the rest, when recorded)

    Returns
    -------
    ``constraints``: class -> {``mode`` (hard / soft; the speed bound is always hard),
    ``violation_max_mm`` and ``violation_p95_mm`` over the active robot-steps (mm; mm/s
    for the speed; None when the run has no such constraint), ``slack_steps``
    (robot-steps whose summed slack of the class exceeds ``SLACK_USED_M``),
    ``slack_sum_m`` (the summed slack over all robot-steps), ``multiplier_max`` and
    ``multiplier_p99`` (of the largest |y| of the class's rows per robot-step, over the
    robot-steps whose QP had rows of the class)}; ``worst_violation_mm``, the largest
    violation (mm) over the position classes (all but the speed); ``infeasible_qps``,
    the QPs reported primal infeasible (None when not recorded).
    """
    viol = true_violations(log)
    modes = dict(zip(QP_CLASSES, log.relaxation_modes or (None,) * 4, strict=True))
    modes["speed"] = "hard"
    classes = {}
    for c, name in enumerate(CONSTRAINT_CLASSES):
        v = viol[name]
        entry = {
            "mode": modes[name],
            "violation_max_mm": None if v is None or not v.size else float(1e3 * v.max()),
            "violation_p95_mm": None
            if v is None or not v.size
            else float(1e3 * np.percentile(v, 95)),
            "slack_steps": None,
            "slack_sum_m": None,
            "multiplier_max": None,
            "multiplier_p99": None,
        }
        if name in QP_CLASSES and log.slack is not None:
            s = log.slack[..., c]
            if modes[name] == "soft" and np.isfinite(s).any():
                entry["slack_steps"] = int(np.sum(s > SLACK_USED_M))
                entry["slack_sum_m"] = float(np.nansum(s))
            y = log.multipliers[..., c]
            y = y[np.isfinite(y)]
            if y.size:
                entry["multiplier_max"] = float(y.max())
                entry["multiplier_p99"] = float(np.percentile(y, 99))
        classes[name] = entry
    worst = [
        e["violation_max_mm"]
        for name, e in classes.items()
        if name != "speed" and e["violation_max_mm"] is not None
    ]
    return {
        "constraints": classes,
        "worst_violation_mm": max(worst, default=0.0),
        "infeasible_qps": None if log.infeasible_qps is None else int(log.infeasible_qps.sum()),
    }


def flat_constraint_metrics(metrics: dict) -> dict:
    """The per-class entries of ``constraint_metrics`` (inside ``run_metrics``) as flat
    columns ``<class>_<key>`` (the sweep's), plus ``worst_violation_mm`` and
    ``infeasible_qps``.

    Parameters
    ----------
    metrics : a dict holding ``constraint_metrics``'s keys (``run_metrics``' output)

    Returns
    -------
    column -> value (None where the run has no such value)
    """
    out = {}
    for name in CONSTRAINT_CLASSES:
        entry = metrics["constraints"][name]
        for key in CLASS_KEYS:
            if name == "speed" and not key.startswith("violation"):
                continue
            out[f"{name}_{key}"] = entry[key]
    out["worst_violation_mm"] = metrics["worst_violation_mm"]
    out["infeasible_qps"] = metrics["infeasible_qps"]
    return out
