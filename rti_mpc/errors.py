"""Exceptions and warnings raised by rti_mpc.

Every exception is also a built-in (``ValueError``) so callers that do not know
this package can still catch it.
"""

from __future__ import annotations

__all__ = ["RtiMpcError", "ScenarioError", "RtiMpcWarning"]


class RtiMpcError(Exception):
    """Base class of every error raised by rti_mpc."""


class ScenarioError(RtiMpcError, ValueError):
    """A scenario file was refused.

    Parameters
    ----------
    path : str
        The file (or built-in name) being loaded.
    key : str
        The dotted key at fault, e.g. ``"limits.u"``; ``""`` for the whole file.
    message : str
        What was expected.
    """

    def __init__(self, path: str, key: str, message: str) -> None:
        self.path = path
        self.key = key
        where = f"{path}: {key}: " if key else f"{path}: "
        super().__init__(where + message)


class RtiMpcWarning(UserWarning):
    """Something worked, but not as the caller may expect."""
