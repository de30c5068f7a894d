"""Errors of flying Crazyflies: each names the drone (its swarm file name) it is about."""

from sqp_formation.errors import SqpFormationError


class CrazyflieError(SqpFormationError):
    """Base class of the errors of connecting to and flying Crazyflies."""


class ConnectError(CrazyflieError):
    """A drone could not be connected (no answer within the timeout, or the link failed)."""


class PreflightError(CrazyflieError):
    """A pre-flight check refused a drone (battery, position); nothing took off."""
