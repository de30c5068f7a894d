"""Run metrics: the keys of the ``--json`` output (documented in the README)."""

import numpy as np

from sims.run_log import RunLog


def summary_stats(values_s: np.ndarray) -> dict[str, float]:
    """Median, mean, p95 and max of times given in seconds, reported in milliseconds."""
    v = 1e3 * np.asarray(values_s, dtype=float).ravel()
    if v.size == 0:
        return {
            "median": float("nan"),
            "mean": float("nan"),
            "p95": float("nan"),
            "max": float("nan"),
        }
    return {
        "median": float(np.median(v)),
        "mean": float(np.mean(v)),
        "p95": float(np.percentile(v, 95)),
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
    if log.obstacle_radii.size:
        d = np.linalg.norm(pos[:, :, None, :] - log.obstacle_centres[:, None, :, :], axis=3)
        gap = d - log.obstacle_radii[None, None, :] - log.robot_radius
        out["min_obstacle_clearance_m"] = float(gap.min())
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
    d = np.linalg.norm(pos[:, :, None, :] - pos[:, None, :, :], axis=3)  # (T+1, M, M)
    d[:, np.arange(M), np.arange(M)] = np.inf
    if log.active is not None:  # a removed robot has left the scene
        gone = ~log.active
        d[gone[:, :, None] | gone[:, None, :]] = np.inf
    nearest = d.min(axis=2)  # (T+1, M)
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
