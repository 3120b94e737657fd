"""User-facing errors of the command-line tools: what a user asked for cannot be done.

The scripts (``train.py``, ``evaluate.py``, ``demo.py``, through :func:`agents.cli.run_main`)
print exactly these as one line and exit with code 2; every other exception keeps its
traceback, because it is a bug to report, not a mistake to correct. The rule is the tuple
:data:`USER_ERRORS`:

* :class:`UserError` and its subclasses, raised by :mod:`agents` for a bad argument or
  config value (:class:`ConfigError`), a missing, truncated or untrusted model file
  (:class:`ModelFileError`) and an output folder that cannot be used (:class:`OutputDirError`);
* :class:`occlusion_ibvs_env.ConfigError`, a bad config file, field or reset option (the
  env cannot import :mod:`agents`; :class:`ConfigError` here derives from it, so one
  ``except`` catches both);
* :class:`safety.ConfigError`, the shield's own bad-setting error.

All derive from ``ValueError``, so library callers that catch ``ValueError`` keep working.
Any other plain ``ValueError`` raised while the scripts build their configs becomes
:class:`ConfigError` there (:func:`agents.cli.config_errors`), never during a run.
"""

from __future__ import annotations

from occlusion_ibvs_env.config_tools import ConfigError as EnvConfigError
from safety import ConfigError as ShieldConfigError


class UserError(ValueError):
    """A mistake in what the user asked for; the message names the value and what is valid."""


class ConfigError(UserError, EnvConfigError):
    """A command-line argument or config value is invalid."""


class ModelFileError(UserError):
    """A model or statistics file is missing, truncated, of an unknown layout, or would run code."""


class OutputDirError(UserError):
    """The output folder is a file, lies under a file, is not writable, is empty text or holds a run."""


#: The exceptions the scripts turn into one line and exit code 2.
USER_ERRORS: tuple[type[BaseException], ...] = (UserError, EnvConfigError, ShieldConfigError)


class RunInterrupted(KeyboardInterrupt):
    """Ctrl-C during a run, raised after the partial results were written.

    The message says what was kept (e.g. the finished episodes and the partial summary);
    ``summary`` holds that summary when there is one. Not a :class:`UserError`: the
    scripts exit with code 130 on it.
    """

    def __init__(self, message: str, summary: dict | None = None):
        super().__init__(message)
        self.summary = summary
