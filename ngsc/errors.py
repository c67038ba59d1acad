"""Errors raised by `ngsc`: one root, a small subclass per kind of bad input."""


class Error(Exception):
    """Root of every error `ngsc` raises on purpose."""


class InvalidStateError(Error, ValueError):
    """A state, pose or command array has the wrong shape or is not finite."""


class InvalidBeliefsError(Error, ValueError):
    """Goal beliefs are negative, not finite, or do not sum to 1."""


class InvalidEnvironmentError(Error, ValueError):
    """An environment breaks a geometric rule (overlap, outside the table, unreachable)."""


class UnknownControllerError(Error, KeyError):
    """A controller name that is not one of DC, NG, LB, OA."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0]) if self.args else ""


class InvalidParameterError(Error, ValueError):
    """A parameter dataclass was given a value outside its range."""


class DependencyNotInstalled(Error, ImportError):
    """An optional dependency of a plot is missing."""


class WeightsError(Error, ValueError):
    """A weights file is missing, truncated, or does not match this network."""
