"""Exceptions of the safety shield (after ``qpsolvers.exceptions``).

``ShieldError`` is the base. ``ConfigError`` (bad filter or wrapper settings) and
``InputError`` (bad state or twist, e.g. NaN) also derive from ``ValueError``, so callers
that catch ``ValueError`` keep working. The filter never raises on an infeasible problem:
that is a result (``FilterResult.feasible=False``), not an error.
"""


class ShieldError(Exception):
    """Base class of every error raised by :mod:`safety`."""


class ConfigError(ShieldError, ValueError):
    """A filter or wrapper setting is invalid; the message names it and its value."""


class InputError(ShieldError, ValueError):
    """A state or reference twist is malformed or not finite; the message shows the value."""
