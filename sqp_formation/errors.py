"""Exceptions for misuse; a failed solve is a status, never an exception."""


class SqpFormationError(Exception):
    """Base class of every error this package raises on purpose."""


class ConfigError(SqpFormationError, ValueError):
    """A configuration or scenario value is missing, of the wrong type or out of range.

    The message starts with the dotted name of the offending field.

    Parameters
    ----------
    field : str
        Dotted name of the offending field (``"solver.eps_rel"``, ``"obstacles[0].radius"``);
        kept as the attribute ``field`` so a caller can prefix the section it came from.
    problem : str
        What is wrong and, where it helps, what was expected; kept as ``problem``.
    """

    def __init__(self, field: str, problem: str):
        self.field = field
        self.problem = problem
        super().__init__(f"{field}: {problem}")

    def __reduce__(self):
        # rebuilt from its two fields (and notes) when unpickled: a worker sends it back
        return type(self), (self.field, self.problem), self.__dict__


class DimensionError(SqpFormationError, ValueError):
    """An array passed to the controller has the wrong shape."""
