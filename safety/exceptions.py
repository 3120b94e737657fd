"""Exceptions of the safety shield (after ``qpsolvers.exceptions``).

``ShieldError`` is the base. ``ConfigError`` (bad filter, solver or wrapper settings: the
message names the argument and its value) and ``InputError`` (bad state, twist or
constraint data, e.g. NaN, or certificate coefficients that overflow: the message names
the quantity) also derive from ``ValueError``, so callers that catch ``ValueError`` keep
working. The filter never raises on an infeasible problem, nor when a solve stops at its
iteration cap: those are results (``FilterResult.feasible=False`` with a ``status``), not
errors.
"""


class ShieldError(Exception):
    """Base class of every error raised by :mod:`safety`."""


class ConfigError(ShieldError, ValueError):
    """A filter or wrapper setting is invalid; the message names it and its value."""


class InputError(ShieldError, ValueError):
    """A state or reference twist is malformed or not finite; the message shows the value."""
