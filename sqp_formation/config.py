"""Frozen configuration dataclasses; every value is checked once, on construction.

Defaults are the thesis's Table 5.1 where it has one; errors name the field
(``ConfigError``). Every key: docs/configuration.md; why the defaults: docs/decisions.md.
"""

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields

import numpy as np

from sqp_formation.errors import ConfigError
from sqp_formation.messages import MAX_HORIZON, SharingPolicy
from sqp_formation.validation import choice, finite_number, integer, positive, shown, vector

MODELS = ("polar", "single_integrator")
MAX_DT = 10.0
"""Longest control period accepted (s)."""
C_INT_MAX = 2**31 - 1
"""Largest iteration count or interval the solvers take (a C int)."""
MAX_SPEED = 100.0
"""Largest ``v_max`` accepted (m/s): above any robot this controller drives (ground robots
and small indoor quadrotors move at a few m/s, racing quadrotors at tens of m/s). A speed
near the float range (1e308) overflows the QP's bounds and every step falls back; a value
this large is a slip of units."""
MIN_SPEED_FLOOR = 1e-9
"""Smallest ``speed_floor`` accepted (m/s): the linearisation's own zero speed
(``linearize.gauss_newton.velocity_directions``). The direction terms of a stage at rest
are scaled by 1 / ``speed_floor``: at 0 that divides by zero (NaN in the QP, every step
falls back and the robots never move), and below 1e-9 m/s the scale outgrows what OSQP can
factorise (at 1e-12 399 of swap2's 400 steps fall back)."""
MAX_SLOTS = 1024
"""Most QP slots of one class (``max_obstacles``, ``avoidance.max_neighbours``,
``formation.max_neighbours``). Each slot is a block of rows at every predicted step (N x
slots rows, plus a slack per row when soft) allocated at setup, filled or not: 1024 holds
every obstacle of the largest ``random`` scenario (1000) and every neighbour of a swarm
four times the largest we run (256 robots). swap2 at N = 20 with 1024 obstacle slots runs
in 2.4 s and 150 MB; 10000 slots took 33 s and 3.5 GB, 1e8 cannot be allocated."""
MAX_SLOT_ROWS = 2**20
"""Most slot rows of one QP: N x (``max_obstacles`` + ``avoidance.max_neighbours``, 0 with
avoidance off, + ``formation.max_neighbours``). Each class is within ``MAX_SLOTS``, but a
long horizon multiplies them, and each slot row costs memory and time at every step: the
limit is about 2 GB and seconds per step, far above any scenario we run (the measured
costs: docs/configuration.md)."""
MIN_GIVE_WAY = 1e-2
"""Smallest ``avoidance.give_way`` accepted: rows against a higher id then cost at most
100 times the relaxation's weights (a premium; the default 3 is a discount). Below, the
price outgrows what OSQP solves (docs/configuration.md)."""
OSQP_INFINITY = 1e30
"""OSQP's infinity (its ``OSQP_INFTY``; the QP's own, ``mpc_qp.INF``): it reads a bound at
or beyond it as infinite, and refuses, printing an error, an update whose lower bound
exceeds the upper one, as a one-sided row's lower bound past it does."""
MAX_WEIGHT = 1e29
"""Largest cost weight or slack price accepted: a sanity cap, not a solver limit. OSQP's
infinity bounds only l and u, not the weights' entries in P and q; a weight past 1e29 is no
cost anyone means, and many weights make steps fall back long before it (where depends
on the weight and on the scenario; docs/configuration.md, "Value limits"), which is
reported as fallbacks, not refused. An infinite price is a constraint
(``Relaxation.mode = "hard"``)."""
MAX_LENGTH = 1e29
"""Longest radius or distance accepted (m: ``RobotGeometry.radius``, ``safety_distance``,
``AvoidanceConfig.safety_margin``, an ``Obstacle``'s radius): the largest power of ten L
whose longest keep-out, 2 (radius + safety_distance + safety_margin) <= 6 L against a robot,
stays below ``OSQP_INFINITY`` with room for the robot's position along the row, to which a
half-plane's bound adds it. Past the infinity a neighbour or an obstacle within the keep-out
makes a row whose lower bound exceeds its upper one, which OSQP refuses."""
_WEIGHT = "config.MAX_WEIGHT, a sanity cap"
_LENGTH = "config.MAX_LENGTH, keep-outs below OSQP's infinity"
MODES = ("hard", "soft")
CONSTRAINT_CLASSES = ("obstacle", "map", "robot", "formation")


@dataclass(frozen=True)
class MPCConfig:
    """Horizon, model, cost weights and bounds of one robot's MPC (thesis eqs. 4.5–4.9).

    Attributes
    ----------
    dt : sampling time Delta T (s)
    horizon : prediction horizon N (steps)
    model : ``"polar"`` (eq. 4.5) or ``"single_integrator"`` (eq. 4.1)
    state_weight, terminal_weight : diagonals of Q, Q_f on the goal error (eq. 4.6)
    input_weight : diagonal of R on (v, phi, omega), eq. 4.6
    effort_weight : diagonal of R_eff on Delta u (eq. 4.9), u_0 against the last input;
        every weight's entries at most ``MAX_WEIGHT``
    v_max : speed bound (m/s), eq. 4.8d; at most ``MAX_SPEED``
    omega_max : yaw-rate bound (rad/s), eq. 4.8d; phi is free
    speed_floor : linearisation speed (m/s) below which the direction phi is held; at least
        ``MIN_SPEED_FLOOR``
    map_bounds : ((x_min, x_max), (y_min, y_max)) in m (eq. 4.8c), or None for none
    """

    dt: float = 0.2
    horizon: int = 20
    model: str = "polar"
    state_weight: tuple[float, float, float] = (10.0, 10.0, 0.1)
    terminal_weight: tuple[float, float, float] = (10.0, 10.0, 0.1)
    input_weight: tuple[float, float, float] = (0.5, 0.001, 0.05)
    effort_weight: tuple[float, float, float] = (0.5, 20.0, 0.05)
    v_max: float = 0.8
    omega_max: float = 0.6
    speed_floor: float = 0.08
    map_bounds: tuple[tuple[float, float], tuple[float, float]] | None = None

    def __post_init__(self):
        positive("dt", self.dt)
        if self.dt > MAX_DT:
            raise ConfigError("dt", f"must be <= {MAX_DT:g} s (a control period), got {self.dt!r}")
        integer("horizon", self.horizon, minimum=1, maximum=MAX_HORIZON)
        choice("model", self.model, MODELS)
        for name in ("state_weight", "terminal_weight", "input_weight", "effort_weight"):
            weights = vector(name, getattr(self, name), 3, True, MAX_WEIGHT, _WEIGHT)
            object.__setattr__(self, name, weights)
        positive("v_max", self.v_max)
        if self.v_max > MAX_SPEED:
            raise ConfigError(
                "v_max", f"must be <= {MAX_SPEED:g} m/s (a robot's top speed), got {self.v_max!r}"
            )
        positive("omega_max", self.omega_max)
        if not finite_number("speed_floor", self.speed_floor) >= MIN_SPEED_FLOOR:
            raise ConfigError(
                "speed_floor",
                f"must be >= {MIN_SPEED_FLOOR:g} m/s (the direction terms at rest scale by "
                f"1 / speed_floor), got {self.speed_floor!r}",
            )
        if self.map_bounds is not None:
            given = self.map_bounds
            if isinstance(given, np.ndarray) and given.ndim == 2:
                given = list(given)  # rows, each checked as a pair below
            if isinstance(given, str) or not isinstance(given, Sequence) or len(given) != 2:
                raise ConfigError(
                    "map_bounds",
                    f"expected ((x_min, x_max), (y_min, y_max)), got {shown(self.map_bounds)}",
                )
            bounds = []
            for axis, pair in zip("xy", given, strict=True):
                lo, hi = vector(f"map_bounds.{axis}", pair, 2)
                if not lo < hi:
                    raise ConfigError(f"map_bounds.{axis}", f"need min < max, got {[lo, hi]}")
                bounds.append((lo, hi))
            object.__setattr__(self, "map_bounds", tuple(bounds))


@dataclass(frozen=True)
class RobotGeometry:
    """Robot radius and safety margin (m); r_safety = radius + safety_distance.

    Attributes
    ----------
    radius : r_robot, the body's radius (m)
    safety_distance : d_safety (m), the margin of eqs. 4.11a–4.13; both at most
        ``MAX_LENGTH``
    """

    radius: float = 0.08
    safety_distance: float = 0.32

    def __post_init__(self):
        positive("radius", self.radius, maximum=MAX_LENGTH, why=_LENGTH)
        positive("safety_distance", self.safety_distance, True, MAX_LENGTH, _LENGTH)

    @property
    def safety_radius(self) -> float:
        """r_safety = r_robot + d_safety (m)."""
        return self.radius + self.safety_distance


@dataclass(frozen=True)
class Relaxation:
    """How one constraint class is enforced: hard rows, or a penalised slack per row.

    Attributes
    ----------
    mode : ``"hard"`` or ``"soft"`` (a slack s >= 0 costing l1_weight s + l2_weight s^2)
    l1_weight : cost per m of slack
    l2_weight : cost per m^2 of slack; both at most ``MAX_WEIGHT``
    """

    mode: str = "soft"
    l1_weight: float = 2000.0
    l2_weight: float = 1000.0

    def __post_init__(self):
        choice("mode", self.mode, MODES)
        positive("l1_weight", self.l1_weight, True, MAX_WEIGHT, _WEIGHT)
        positive("l2_weight", self.l2_weight, True, MAX_WEIGHT, _WEIGHT)

    @property
    def soft(self) -> bool:
        """True when the class is soft (a penalised slack per row)."""
        return self.mode == "soft"


@dataclass(frozen=True)
class RelaxationConfig:
    """A ``Relaxation`` per constraint class.

    Attributes
    ----------
    obstacle : the obstacle half-planes (eq. 4.11a)
    map : the map box (eq. 4.8c)
    robot : the robot half-planes (eqs. 4.12, 4.13)
    formation : the formation band (``FormationConfig.band``)
    """

    obstacle: Relaxation = field(default_factory=Relaxation)
    map: Relaxation = field(default_factory=Relaxation)
    robot: Relaxation = field(default_factory=Relaxation)
    formation: Relaxation = field(
        default_factory=lambda: Relaxation(l1_weight=50.0, l2_weight=50.0)
    )

    def __post_init__(self):
        for f in fields(self):
            if not isinstance(getattr(self, f.name), Relaxation):
                raise ConfigError(f.name, "expected a Relaxation")


@dataclass(frozen=True)
class SolverConfig:
    """QP solver settings (OSQP 1.x names) and our acceptance check of a solution.

    Attributes
    ----------
    backend : ``"osqp"``, ``"piqp"``, ``"osqp+piqp"`` (value updates; the last hands the QPs
        OSQP has not solved within ``handover_iterations`` to PIQP) or a qpsolvers name,
        e.g. ``"clarabel"``
    eps_abs, eps_rel : OSQP's absolute and relative termination tolerances
    max_iter : OSQP's ADMM iteration limit per QP; PIQP's, and the iteration limit of the
        qpsolvers solvers that take one (``qpsolvers_backend.LIMIT_OPTIONS``)
    polish : OSQP's solution polishing
    adaptive_rho : OSQP's adaptive step size rho
    scaling : OSQP's Ruiz equilibration passes, re-run at every matrix update; 0 for none
    check_termination : OSQP's ADMM iterations between termination checks (its default,
        25); ``refine_eps_rel``'s continuation follows a "solved" at the first check
    rho : OSQP's initial ADMM step size (its default, 0.1; adapted when ``adaptive_rho``)
    time_limit : OSQP's time limit per solve (s), and that of the qpsolvers solvers that
        take one (``qpsolvers_backend.LIMIT_OPTIONS``); 0 for none
    residual_tolerance : largest row violation accepted from a "solved" QP (row units)
    max_abs_value : a solution with a larger entry is rejected
    origin : QP coordinates: ``"world"``, or ``"robot"`` (centred on the robot)
    refine_eps_rel : an early "solved" resumes to this ``eps_rel``; 0 turns it off
    refine_check_termination : OSQP's ADMM iterations between termination checks in that
        continuation (it stops at the first multiple that meets ``refine_eps_rel``); None
        for ``check_termination``'s
    handover_iterations : ``"osqp+piqp"``: OSQP's ADMM iterations per solve before PIQP
        takes the QP
    piqp_eps : PIQP's tolerances (``"piqp"`` and ``"osqp+piqp"``): its absolute and
        relative residual and duality-gap tolerances all take this value. Tighter than
        ``eps_abs``: an interior-point answer at 1e-3 can wander along directions the
        linearised cost hardly charges and the true cost does
    """

    backend: str = "osqp"
    eps_abs: float = 1e-3
    eps_rel: float = 1e-3
    max_iter: int = 4000
    polish: bool = False
    adaptive_rho: bool = True
    scaling: int = 10
    check_termination: int = 25
    rho: float = 0.1
    time_limit: float = 0.0
    residual_tolerance: float = 1e-2
    max_abs_value: float = 1e5
    origin: str = "world"
    refine_eps_rel: float = 2e-4
    refine_check_termination: int | None = None
    handover_iterations: int = 50
    piqp_eps: float = 1e-6

    def __post_init__(self):
        choice("origin", self.origin, ("world", "robot"))
        if not isinstance(self.backend, str) or not self.backend:
            raise ConfigError("backend", f"expected a solver name, got {self.backend!r}")
        positive("eps_abs", self.eps_abs)
        positive("eps_rel", self.eps_rel, allow_zero=True)
        positive("refine_eps_rel", self.refine_eps_rel, allow_zero=True)
        # the solvers hold these in C ints
        integer("max_iter", self.max_iter, minimum=1, maximum=C_INT_MAX)
        integer("scaling", self.scaling, minimum=0, maximum=C_INT_MAX)
        integer("check_termination", self.check_termination, minimum=1, maximum=C_INT_MAX)
        integer("handover_iterations", self.handover_iterations, minimum=1, maximum=C_INT_MAX)
        positive("piqp_eps", self.piqp_eps)
        if self.refine_check_termination is not None:
            integer(
                "refine_check_termination",
                self.refine_check_termination,
                minimum=1,
                maximum=C_INT_MAX,
            )
        positive("rho", self.rho)
        positive("time_limit", self.time_limit, allow_zero=True)
        positive("residual_tolerance", self.residual_tolerance)
        positive("max_abs_value", self.max_abs_value)
        for name in ("polish", "adaptive_rho"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(name, f"expected true or false, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class SQPConfig:
    """Sequential convexification: one QP per step, or an SQP run to convergence.

    Attributes
    ----------
    mode : ``"rti"`` (one QP per step) or ``"converged"`` (trust-region SQP)
    max_iterations : converged mode: most QPs per step
    tolerance : converged mode: stop when no state or input changes by more (its units)
    trust_region : converged mode: input step limit, a fraction of the input range
    crawl_cone : real-time iteration: keep slowing stages' velocity within 67.5 degrees
        of the held direction (linearised v >= 0, eq. 4.8d)
    hold_check : real-time iteration: linearise around holding still when that is cheaper
        and the shifted plan turns sharply
    hold_check_turn : the turn (rad) that trips the hold check
    hold_check_radius : the hold check applies within this distance (m) of the goal only
        (inf: everywhere)
    rest_damping : real-time iteration: weight per (m/s)^2 on velocity changes at stages
        below ``speed_floor``; 0 turns it off; at most ``MAX_WEIGHT``
    """

    mode: str = "rti"
    max_iterations: int = 15
    tolerance: float = 1e-3
    trust_region: float = 0.5
    crawl_cone: bool = True
    hold_check: bool = True
    hold_check_turn: float = 1.0
    hold_check_radius: float = 0.5
    rest_damping: float = 50.0

    def __post_init__(self):
        choice("mode", self.mode, ("rti", "converged"))
        integer("max_iterations", self.max_iterations, minimum=1)
        positive("tolerance", self.tolerance)
        positive("trust_region", self.trust_region)
        for name in ("crawl_cone", "hold_check"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(name, f"expected true or false, got {getattr(self, name)!r}")
        positive("hold_check_turn", self.hold_check_turn)
        radius = self.hold_check_radius
        if isinstance(radius, bool) or not isinstance(radius, int | float) or not radius > 0:
            raise ConfigError("hold_check_radius", f"must be positive (or inf), got {radius!r}")
        positive("rest_damping", self.rest_damping, True, MAX_WEIGHT, _WEIGHT)


AVOIDANCE_MODES = ("buffered", "one_sided", "priority", "off")


@dataclass(frozen=True)
class AvoidanceConfig:
    """Reciprocal avoidance from what neighbours share (thesis §4.5–4.6).

    Attributes
    ----------
    sharing : ``"position"`` (eq. 4.12), ``"full"`` (eq. 4.13), ``"exponential"`` or
        ``"uniform"``
    rate : exponential sharing's rate R (>= 2)
    stride : uniform sharing's stride s (steps)
    mode : ``"buffered"``, ``"one_sided"``, ``"priority"`` or ``"off"``
    interpolate : fill the steps between a neighbour's samples (else skip them, the thesis)
    communication_radius : neighbours farther than this (m) are not constrained
    max_neighbours : neighbour slots per predicted step in the QP (the nearest fill them),
        at most ``MAX_SLOTS``
    right_hand_bias : buffered mode: rotation of the separating line (rad)
    give_way : rows against a higher id cost ``l1_weight / give_way``
    safety_layer : keep the applied command's first step in the buffered Voronoi cell
        against every neighbour within reach (``sqp_formation.safety``: the guarantee and
        its assumptions)
    safety_hold : the layer stands still at its first step, before anyone has been heard
    safety_resolve : a robot pinned in a corner of its cell flies the layer's right-hand
        rule (``safety.right_hand_step``)
    safety_slide : each line of the layer's cell slides along its normal just far enough
        that both robots' shared next positions are on their sides, where possible
        (``safety.buffered_cell``)
    safety_margin : extra clearance (m) between robots beyond 2 r_safety, for process
        noise: the QP's robot rows, the reference's and the safety layer's cell keep robots
        2 (r_safety + ``safety_margin``) apart (``ControllerConfig.robot_keep_out``); the
        obstacles' keep-out and the metrics keep r_safety (0: the layer of the guarantee);
        at most ``MAX_LENGTH``
    """

    sharing: str = "exponential"
    rate: int = 2
    stride: int = 3
    mode: str = "buffered"
    interpolate: bool = True
    communication_radius: float = 4.0
    max_neighbours: int = 4
    right_hand_bias: float = 0.2
    give_way: float = 3.0
    safety_layer: bool = True
    safety_hold: bool = True
    safety_resolve: bool = True
    safety_slide: bool = True
    safety_margin: float = 0.0

    def __post_init__(self):
        SharingPolicy(self.sharing, self.rate, self.stride)
        for name in ("safety_layer", "safety_hold", "safety_resolve", "safety_slide"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(name, f"expected true or false, got {getattr(self, name)!r}")
        choice("mode", self.mode, AVOIDANCE_MODES)
        if not isinstance(self.interpolate, bool):
            raise ConfigError("interpolate", f"expected true or false, got {self.interpolate!r}")
        positive("communication_radius", self.communication_radius)
        integer("max_neighbours", self.max_neighbours, minimum=0, maximum=MAX_SLOTS)
        finite_number("right_hand_bias", self.right_hand_bias)
        if not positive("give_way", self.give_way) >= MIN_GIVE_WAY:
            raise ConfigError(
                "give_way",
                f"must be >= {MIN_GIVE_WAY:g} (rows against a higher id cost "
                f"l1_weight / give_way), got {self.give_way!r}",
            )
        positive("safety_margin", self.safety_margin, True, MAX_LENGTH, _LENGTH)
        if abs(self.right_hand_bias) >= math.pi / 2:
            raise ConfigError(
                "right_hand_bias", f"must be within (-pi/2, pi/2), got {self.right_hand_bias}"
            )

    @property
    def layered(self) -> bool:
        """Whether the safety layer runs: ``safety_layer`` with robot avoidance on (``mode``
        not ``"off"``: avoidance off is off)."""
        return self.safety_layer and self.mode != "off"

    @property
    def policy(self) -> SharingPolicy:
        """The ``SharingPolicy`` of ``sharing``, ``rate`` and ``stride``; with the safety
        layer it also shares n = 1, where the applied command takes the robot."""
        return SharingPolicy(self.sharing, self.rate, self.stride, next_step=self.layered)

    @property
    def slots(self) -> int:
        """Neighbour slots in the QP (0 when avoidance is off)."""
        return 0 if self.mode == "off" else self.max_neighbours

    @property
    def communication_radius_squared(self) -> float:
        """``communication_radius`` squared (m^2); inf for a radius whose square is past
        the float range (above about 1.3e154 m: every robot is within reach)."""
        try:  # ``**``, not ``*``: the bits closed loops had; float: an int's square is exact
            return float(self.communication_radius) ** 2
        except OverflowError:  # a Python float's ``**`` raises where ``*`` would give inf
            return math.inf


@dataclass(frozen=True)
class FormationConfig:
    """Formation cost of one robot (thesis eq. 4.14), convexified by Gauss–Newton.

    Attributes
    ----------
    weight : S0 on (||q_i - q_j|| - d_bar_ij)^2 per neighbour and step (per m^2)
    heading_weight : S1 on the wrapped (theta_i - theta_j)^2 (per rad^2)
    damping : proximal weight (per m^2 and step) on the change of planned positions; the
        three weights at most ``MAX_WEIGHT``
    band : |d_ij - d_bar_ij| <= band (m) as constraints, or None for the cost alone
    max_neighbours : formation-neighbour slots in the QP, at most ``MAX_SLOTS``; 0 disables
        formation terms
    """

    weight: float = 3000.0
    heading_weight: float = 0.5
    damping: float = 100.0
    band: float | None = None
    max_neighbours: int = 0

    def __post_init__(self):
        for name in ("weight", "heading_weight", "damping"):
            positive(name, getattr(self, name), True, MAX_WEIGHT, _WEIGHT)
        if self.band is not None:
            positive("band", self.band)
        integer("max_neighbours", self.max_neighbours, minimum=0, maximum=MAX_SLOTS)


@dataclass(frozen=True)
class ControllerConfig:
    """Everything one robot's convex MPC needs; fixed at setup.

    Attributes
    ----------
    mpc : horizon, model, weights, bounds (top level of a scenario's ``[controller]``)
    robot : radius and safety distance
    relaxation : hard or soft, per constraint class
    solver : QP back-end, tolerances, acceptance check
    sqp : real-time iteration or converged SQP
    avoidance : sharing and reciprocal avoidance
    formation : formation cost
    max_obstacles : obstacle slots in the QP (the nearest obstacles fill them), at most
        ``MAX_SLOTS``
    """

    mpc: MPCConfig = field(default_factory=MPCConfig)
    robot: RobotGeometry = field(default_factory=RobotGeometry)
    relaxation: RelaxationConfig = field(default_factory=RelaxationConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    sqp: SQPConfig = field(default_factory=SQPConfig)
    avoidance: AvoidanceConfig = field(default_factory=AvoidanceConfig)
    formation: FormationConfig = field(default_factory=FormationConfig)
    max_obstacles: int = 4

    @property
    def robot_keep_out(self) -> float:
        """Half the distance robots keep from each other (m): r_safety +
        ``avoidance.safety_margin``."""
        return self.robot.safety_radius + self.avoidance.safety_margin

    def __post_init__(self):
        integer("max_obstacles", self.max_obstacles, minimum=0, maximum=MAX_SLOTS)
        for name, kind in (
            ("avoidance", AvoidanceConfig),
            ("formation", FormationConfig),
            ("mpc", MPCConfig),
            ("robot", RobotGeometry),
            ("relaxation", RelaxationConfig),
            ("solver", SolverConfig),
            ("sqp", SQPConfig),
        ):
            if not isinstance(getattr(self, name), kind):
                raise ConfigError(name, f"expected {kind.__name__}")
        obstacles, robots = self.max_obstacles, self.avoidance.slots
        formation, horizon = self.formation.max_neighbours, self.mpc.horizon
        if horizon * (obstacles + robots + formation) > MAX_SLOT_ROWS:
            raise ConfigError(
                "horizon",
                f"{horizon} steps x {obstacles + robots + formation} slots (max_obstacles "
                f"{obstacles} + avoidance's {robots} + formation.max_neighbours {formation}) "
                f"is {horizon * (obstacles + robots + formation)} slot rows, at most "
                f"{MAX_SLOT_ROWS} (config.MAX_SLOT_ROWS)",
            )
