"""Frozen configuration dataclasses; every value is checked once, on construction.

Defaults are the thesis's Table 5.1. Errors name the field (``ConfigError``), so the
scenario loader can prefix the section they came from.
"""

import math
from dataclasses import dataclass, field, fields

from sqp_formation.errors import ConfigError
from sqp_formation.messages import SharingPolicy
from sqp_formation.validation import choice, finite_number, integer, positive, vector

MODELS = ("polar", "single_integrator")
MODES = ("hard", "soft")
CONSTRAINT_CLASSES = ("obstacle", "map", "robot", "formation")


@dataclass(frozen=True)
class MPCConfig:
    """Horizon, model and cost weights of one robot's MPC (thesis eqs. 4.5–4.9).

    Weights are the diagonals for the polar model, state (x, y, theta) and input
    (v, phi, omega). The single integrator uses the first two state weights and the speed
    weight for both velocity components.

    Attributes
    ----------
    dt : sampling time Delta T (s)
    horizon : prediction horizon N (steps)
    state_weight, terminal_weight : diagonals of Q and Q_f (eq. 4.6)
    input_weight : diagonal of R (eq. 4.6)
    effort_weight : diagonal of R_eff on Delta u (eq. 4.9), including Delta u_0 against
        the last applied input
    v_max : speed bound (m/s); omega_max : yaw-rate bound (rad/s). The velocity direction
        phi relative to the heading is free (a quadrotor flies in any direction).
    speed_floor : below this linearisation speed (m/s) the velocity direction is undefined;
        the controller then keeps the previous phi and scales direction changes by this speed
        (see ``sqp_formation.controller``)
    map_bounds : ((x_min, x_max), (y_min, y_max)) in m, or None for no map constraint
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
        integer("horizon", self.horizon, minimum=1)
        choice("model", self.model, MODELS)
        for name in ("state_weight", "terminal_weight", "input_weight", "effort_weight"):
            object.__setattr__(self, name, vector(name, getattr(self, name), 3, nonneg=True))
        positive("v_max", self.v_max)
        positive("omega_max", self.omega_max)
        positive("speed_floor", self.speed_floor, allow_zero=True)
        if self.map_bounds is not None:
            bounds = []
            for axis, pair in zip("xy", self.map_bounds, strict=False):
                lo, hi = vector(f"map_bounds.{axis}", pair, 2)
                if not lo < hi:
                    raise ConfigError(f"map_bounds.{axis}", f"need min < max, got {[lo, hi]}")
                bounds.append((lo, hi))
            if len(bounds) != 2:
                raise ConfigError("map_bounds", "expected ((x_min, x_max), (y_min, y_max))")
            object.__setattr__(self, "map_bounds", tuple(bounds))


@dataclass(frozen=True)
class RobotGeometry:
    """Robot radius and safety margin (m); r_safety = radius + safety_distance."""

    radius: float = 0.08
    safety_distance: float = 0.32

    def __post_init__(self):
        positive("radius", self.radius)
        positive("safety_distance", self.safety_distance, allow_zero=True)

    @property
    def safety_radius(self) -> float:
        """r_safety = r_robot + d_safety (m)."""
        return self.radius + self.safety_distance


@dataclass(frozen=True)
class Relaxation:
    """How one constraint class is enforced.

    ``hard``: as a constraint. ``soft``: with a slack s >= 0 per constraint row, penalised
    by ``l1_weight * s + l2_weight * s**2``. The L1 term is an exact penalty: when the hard
    problem is feasible and the weight exceeds the constraint's multiplier, the soft
    problem has the same solution. Where classes conflict the cheaper slack is spent: with
    the robot rows' l1 above the obstacle rows' (5000 against 2000), ``narrow_passage``
    cuts 6 mm into a wall.
    """

    mode: str = "soft"
    l1_weight: float = 2000.0
    l2_weight: float = 1000.0

    def __post_init__(self):
        choice("mode", self.mode, MODES)
        positive("l1_weight", self.l1_weight, allow_zero=True)
        positive("l2_weight", self.l2_weight, allow_zero=True)

    @property
    def soft(self) -> bool:
        return self.mode == "soft"


@dataclass(frozen=True)
class RelaxationConfig:
    """Relaxation per constraint class."""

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
    """QP solver settings (OSQP 1.x names) and our own acceptance check of its solution.

    ``backend`` is ``"osqp"`` (native: value updates, warm start) or any solver name that
    qpsolvers finds installed (e.g. ``"clarabel"``), solved from scratch each time.

    ``residual_tolerance`` is the largest constraint violation ||max(l - Az, Az - u, 0)||_inf
    we accept from a solution OSQP calls solved (rows are in m, rad or m/s, so 1e-2 is 1 cm);
    ``max_abs_value`` rejects finite garbage. The default accuracy (1e-3) is what a 5 Hz
    control loop needs; tighten it for offline comparisons (``eps_rel = 1e-4``: 1.1-1.7
    times the median OSQP time, swap4 p95 2.2 -> 7.0 ms).

    ``refine_eps_rel`` (2e-4): a QP that OSQP calls solved at its first termination check
    (25 ADMM iterations) resumes from its last iterate until ``eps_rel = refine_eps_rel``;
    0 (or a value not below ``eps_rel``) turns this off. OSQP's relative criterion scales
    with the data (||q|| is about 70 on ``swap4``, from the goal's coordinates), so late in
    a run the warm start itself passes the first check at 1e-3 and the plan barely moves:
    without the refinement ``compare swap4``'s worst sample is 19.5 % above the reference's
    true cost. Those early stops are the cheap QPs; the ones that need more iterations keep
    ``eps_rel``, where a plain ``eps_rel = 1e-4`` lengthens them too (a 4-seed slice of the
    full grid took 2.48 times as long). An early stop is also an implicit damping (it
    returns nearly the previous plan), so the refinement needs the crawl cone, the rest
    damping (``SQPConfig``), a third of the formation damping (``FormationConfig``) and the
    give-way price (``AvoidanceConfig``) beside it (README, "The nonlinear reference").

    ``origin``: ``"world"`` solves the QP in world coordinates, ``"robot"`` in coordinates
    centred on the robot's measured position (the same QP, shifted by value only). OSQP's
    relative tolerances scale with the size of the data, so in world coordinates its accuracy
    falls with the distance from the world's origin: with the scenario moved 100 m out,
    ``narrow_passage`` no longer reaches (598 fallbacks: solutions fail the residual check)
    and ``swap4`` falls back 58 times; 1000 m out ``obstacle`` and ``swap4`` fail too.
    Centred on the robot the closed loop is the same at any offset (tested to 1e5 m). The
    default stays ``"world"`` because every published result was measured with it (and the
    formation scenarios, sensitive to the solver's accuracy, move: ``reconfigure`` ends
    10 % off its shape with ``"robot"``).
    """

    backend: str = "osqp"
    eps_abs: float = 1e-3
    eps_rel: float = 1e-3
    max_iter: int = 4000
    polish: bool = False
    adaptive_rho: bool = True
    time_limit: float = 0.0
    residual_tolerance: float = 1e-2
    max_abs_value: float = 1e5
    origin: str = "world"
    refine_eps_rel: float = 2e-4

    def __post_init__(self):
        choice("origin", self.origin, ("world", "robot"))
        if not isinstance(self.backend, str) or not self.backend:
            raise ConfigError("backend", f"expected a solver name, got {self.backend!r}")
        positive("eps_abs", self.eps_abs)
        positive("eps_rel", self.eps_rel, allow_zero=True)
        positive("refine_eps_rel", self.refine_eps_rel, allow_zero=True)
        integer("max_iter", self.max_iter, minimum=1)
        positive("time_limit", self.time_limit, allow_zero=True)
        positive("residual_tolerance", self.residual_tolerance)
        positive("max_abs_value", self.max_abs_value)
        for name in ("polish", "adaptive_rho"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(name, f"expected true or false, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class SQPConfig:
    """Sequential convexification.

    ``mode="rti"``: one QP per control step (real-time iteration). ``mode="converged"``:
    re-linearise around each QP solution until the largest change of a state or input is below
    ``tolerance`` or ``max_iterations`` QPs were solved; each QP's inputs stay within
    ``trust_region`` times the input range of the linearisation point.

    ``crawl_cone`` (real-time iteration, polar robot; on by default): stages whose
    linearisation speed is below ``MPCConfig.speed_floor`` behind a faster stage of the same
    plan (a robot slowing down) keep their velocity within 67.5 degrees of the held
    direction e: two facets of the speed polygon get one-sided bounds, a value change only.
    The Gauss–Newton terms see a reversal along e at a crawl as a cheap negative speed; in
    the thesis's inputs it is phi turned by pi (the converged mode's e . w >= 0 row,
    eq. 4.8d, plays the same part). On ``compare pentagon``'s worst sample without it the
    cone alone takes the real-time iteration from +52.9 % to +11.2 % above the reference's
    true cost. Only on stages behind a faster one: a robot at rest must stay free to back
    off (``narrow_passage`` deadlocks with a forward row at every stage).

    ``rest_damping`` (real-time iteration, polar robot; 50 by default, 0 = off): a
    Levenberg–Marquardt term ``rest_damping * ||(a_n, b_n) - (a_bar_n, b_bar_n)||^2`` (per
    (m/s)^2 and stage) at every stage the shifted plan moves slower than
    ``MPCConfig.speed_floor``. There the direction is held and the phi terms' gradient is
    1 / speed_floor, a model only within about the floor of the shifted plan's velocity. A
    QP solved accurately (``SolverConfig.refine_eps_rel``) leaves that region: it plans
    bursts of speed inside a stop, the next plan is as erratic, and a robot that must turn
    on the spot at its goal wanders around it. OSQP's early stops at 1e-3 hide this (they
    return nearly the warm start). From rest to six goals with the refinement at 2e-4 and
    the crawl cone, the largest distance from the goal after 12 s is 0.58-1.0 m on four of
    them without the term; with 50, 1-2 mm on five and 0.59 m on (-1, 1, 3.0), which the
    hold check settles with one restart; 200 settles all six but puts ``compare swap4``'s
    worst sample at +8.3 % (100: +5.7 %, 50: +2.5 %).

    ``hold_check`` (real-time iteration, polar robot; off by default): when the shifted plan
    turns its direction of motion by more than ``hold_check_turn`` (rad) between two
    consecutive stages faster than the speed floor, its true merit is compared with that of
    holding still, and if holding still is cheaper the step linearises around holding
    still (cold start). Without it a robot that must turn on the spot at its goal (by 2
    rad or more) wanders around the goal at up to full speed: the Gauss–Newton phi terms
    around an erratic plan charge a stop with that plan's phi changes, which the true cost
    does not, and each QP plan is as erratic as the last (README, "Known defects"). Smooth
    plans never trip it (the jump test costs about 10 us a step; the merit, 0.24 ms, is only
    evaluated when it trips). Off by default. Measured with the defaults before the
    refinement, on the full grid (6450 trials, 42 min either way) it costs the pentagon with
    full sharing at N = 40 its reaches (104 of 150 against 147 of 150; the failures are
    under process noise) and position sharing its few passes of the narrow passage (1 of
    600 against 186), while the pentagon with exp2 (600 of 600 against 593), the narrow
    passage with exp2 at N = 20 (149 against 142) and swap2 with position sharing at N = 40
    (150 against 148) gain; and it moves the formation closed loops (``reconfigure``
    arrives in 52.8 s instead of 35.0 s, 0.3 % off its shape instead of 4.7 %; with the
    refinement, the cone and damping 100 but no rest damping it no longer reaches, 104
    restarts).
    """

    mode: str = "rti"
    max_iterations: int = 15
    tolerance: float = 1e-3
    trust_region: float = 0.5
    crawl_cone: bool = True
    hold_check: bool = False
    hold_check_turn: float = 1.0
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
        positive("rest_damping", self.rest_damping, allow_zero=True)

    @property
    def iterations(self) -> int:
        return 1 if self.mode == "rti" else self.max_iterations


AVOIDANCE_MODES = ("buffered", "one_sided", "priority", "off")


@dataclass(frozen=True)
class AvoidanceConfig:
    """Reciprocal avoidance from what neighbours share (thesis §4.5–4.6).

    Attributes
    ----------
    sharing, rate, stride : what this robot shares each step (``SharingPolicy``):
        ``"position"``, ``"full"``, ``"exponential"`` (rate R) or ``"uniform"`` (stride s)
    mode : ``"buffered"``: both robots of a pair take the same separating line, the
        perpendicular bisector of their two shared plans, and each keeps r_safety from it;
        ``"one_sided"``: my plan keeps 2 r_safety from the neighbour's plan, the half-plane
        oriented from my linearisation point; ``"priority"``: one-sided against neighbours
        with a lower id only (they do not yield to me); ``"off"``: no robot constraints
    interpolate : fill the predicted steps between a neighbour's samples by linear
        interpolation (otherwise only steps that were sent are constrained, as in the thesis)
    communication_radius : neighbours farther than this (m) are not constrained
    max_neighbours : neighbour slots in the QP; at each predicted step the nearest
        neighbours fill them
    right_hand_bias : buffered mode: rotate each pair's separating line by this angle (rad)
        so both pass on their right; breaks the symmetric standoffs of swaps early
    give_way : my robot rows against a neighbour with a higher id (one that gives way to
        me in a conflict) cost ``l1_weight / give_way``; rows against a lower id keep
        ``l1_weight``. The same in the QP, the converged mode's merit and the reference.
        A pair keeps apart only if at least one of the two keeps its half-plane; priced
        alike, both can spend slack on the same line when a crossing leaves a robot little
        room (swap4, full sharing, noise 2, seed 29, with the refinement: robot 2 planned
        1.3 m into robot 0's side and robot 0 0.36 m into robot 2's, until they touched).
        At 3 (the default; 1 prices every neighbour alike) the senior spends the slack and
        the junior keeps its line, and the crossing resolves early
        (``tests/test_neighbours.py``). A discount, not a premium, so that no robot row is
        dearer than an obstacle row: with the junior's rows at 3 x 2000 the QP spent
        obstacle slack instead (``narrow_passage`` clearance 0.290 m against 0.319 m)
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

    def __post_init__(self):
        SharingPolicy(self.sharing, self.rate, self.stride)
        choice("mode", self.mode, AVOIDANCE_MODES)
        if not isinstance(self.interpolate, bool):
            raise ConfigError("interpolate", f"expected true or false, got {self.interpolate!r}")
        positive("communication_radius", self.communication_radius)
        integer("max_neighbours", self.max_neighbours, minimum=0)
        finite_number("right_hand_bias", self.right_hand_bias)
        positive("give_way", self.give_way)
        if abs(self.right_hand_bias) >= math.pi / 2:
            raise ConfigError(
                "right_hand_bias", f"must be within (-pi/2, pi/2), got {self.right_hand_bias}"
            )

    @property
    def policy(self) -> SharingPolicy:
        return SharingPolicy(self.sharing, self.rate, self.stride)

    @property
    def slots(self) -> int:
        """Neighbour slots in the QP (0 when avoidance is off)."""
        return 0 if self.mode == "off" else self.max_neighbours


@dataclass(frozen=True)
class FormationConfig:
    """Formation cost of one robot (thesis eq. 4.14), convexified by Gauss–Newton.

    Attributes
    ----------
    weight : S0 on (||q_i - q_j|| - d_ij)^2 per neighbour and predicted step
    heading_weight : S1 on the wrapped (theta_i - theta_j)^2 (polar robot)
    damping : weight (per m^2 and step) on my predicted positions' change from the shifted
        previous plan while I have formation neighbours. The neighbours' plans are one step
        old, so a stiff formation cost alone makes the robots chase each other's stale
        plans and oscillate; this proximal term damps that (a proximal Jacobi step).
        Without it ``pentagon`` wanders (mean path 11.6 m instead of 7.6 m, 34 s to arrive).
        It pulls real-time-iteration plans toward the previous one: with the refinement
        (``SolverConfig.refine_eps_rel``) and the crawl cone, ``compare pentagon`` is up to
        +10.2 % above the reference's true cost at 300 and +1.8 % at 100 (the default;
        300 until the refinement was)
    band : optional band |d_ij - d_bar_ij| <= band (m) as constraints, hard or soft per
        ``relaxation.formation``; None for the cost alone
    max_neighbours : formation-neighbour slots in the QP (the graph degree it can hold);
        0 disables formation terms
    """

    weight: float = 3000.0
    heading_weight: float = 0.5
    damping: float = 100.0
    band: float | None = None
    max_neighbours: int = 0

    def __post_init__(self):
        positive("weight", self.weight, allow_zero=True)
        positive("heading_weight", self.heading_weight, allow_zero=True)
        positive("damping", self.damping, allow_zero=True)
        if self.band is not None:
            positive("band", self.band)
        integer("max_neighbours", self.max_neighbours, minimum=0)


@dataclass(frozen=True)
class ControllerConfig:
    """Everything one robot's convex MPC needs; fixed at setup.

    ``max_obstacles`` is the number of obstacle slots in the QP: the nearest obstacles
    fill them each step and unused slots get infinite bounds, so the sparsity pattern
    never changes.
    """

    mpc: MPCConfig = field(default_factory=MPCConfig)
    robot: RobotGeometry = field(default_factory=RobotGeometry)
    relaxation: RelaxationConfig = field(default_factory=RelaxationConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    sqp: SQPConfig = field(default_factory=SQPConfig)
    avoidance: AvoidanceConfig = field(default_factory=AvoidanceConfig)
    formation: FormationConfig = field(default_factory=FormationConfig)
    max_obstacles: int = 4

    def __post_init__(self):
        integer("max_obstacles", self.max_obstacles, minimum=0)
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
