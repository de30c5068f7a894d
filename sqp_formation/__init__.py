"""sqp-formation: convexified sequential-QP distributed MPC for quadrotor formations."""

from linearize import PolarKinematics, SingleIntegrator
from sqp_formation.config import (
    ControllerConfig,
    MPCConfig,
    Relaxation,
    RelaxationConfig,
    RobotGeometry,
    SolverConfig,
    SQPConfig,
)
from sqp_formation.controller import SQPController
from sqp_formation.errors import ConfigError, DimensionError, SqpFormationError
from sqp_formation.obstacles import Obstacle
from sqp_formation.results import StepResult
from sqp_formation.status import SolveStatus

__all__ = [
    "ConfigError",
    "ControllerConfig",
    "DimensionError",
    "MPCConfig",
    "Obstacle",
    "PolarKinematics",
    "Relaxation",
    "RelaxationConfig",
    "RobotGeometry",
    "SQPConfig",
    "SQPController",
    "SingleIntegrator",
    "SolveStatus",
    "SolverConfig",
    "SqpFormationError",
    "StepResult",
]
