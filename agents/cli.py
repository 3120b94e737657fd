"""The one error path and the run-folder rules of ``train.py``, ``evaluate.py`` and ``demo.py``.

Each script parses its arguments, then *validates everything* (configs, model files, the
output folder) before it writes anything, then runs. :func:`run_main` gives all three the
same ending:

* a :data:`agents.errors.USER_ERRORS` exception: one line ``<script>: error: <message>`` on
  stderr, exit code 2 (argparse's code for a bad command line);
* :class:`agents.errors.RunInterrupted` (Ctrl-C, after the partial results were written):
  one line saying what was kept, exit code 130 (128 + SIGINT, the shell's convention); a
  bare ``KeyboardInterrupt`` (Ctrl-C while validating or starting): one line, code 130;
* anything else: the normal traceback, since it is a bug, not a mistake of the user.

Run folders (:func:`check_out_dir`, :func:`prepare_out_dir`): ``--out`` must be a folder
that can be created and written; an existing non-empty folder is refused unless
``--overwrite`` is given, and ``--overwrite`` empties it first (so no stale TensorBoard run
or plot stays beside the new ones), but only if it holds the ``command.txt`` every run of
these scripts writes: a folder that is not a run folder is never emptied.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import sys
import tempfile
from pathlib import Path
from typing import Callable, Iterator

from agents.errors import USER_ERRORS, ConfigError, OutputDirError, RunInterrupted, UserError

#: File every run folder of the scripts holds; ``--overwrite`` empties only such folders.
RUN_MARKER = "command.txt"
EXIT_USER_ERROR = 2
EXIT_INTERRUPTED = 130


def run_main(prog: str, body: Callable[[], int | None]) -> int:
    """Run ``body()`` with the scripts' error path (module docstring); returns the exit code.

    Ctrl-C raises ``KeyboardInterrupt`` during ``body()`` even when SIGINT was inherited as
    ignored (a job started in the background by a non-interactive shell, as CI runners and
    scripts do): otherwise the interrupt would be dropped and the run go on to the end.
    """
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return int(body() or 0)
    except USER_ERRORS as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return EXIT_USER_ERROR
    except RunInterrupted as e:
        print(f"{prog}: interrupted: {e}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except KeyboardInterrupt:
        print(f"{prog}: interrupted before any result was written", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        signal.signal(signal.SIGINT, previous)


@contextlib.contextmanager
def config_errors() -> Iterator[None]:
    """Turn a ``ValueError`` raised while *building a config* into :class:`ConfigError`.

    The environment's ``EnvConfig`` (which cannot import :mod:`agents`) reports a bad field
    as a plain ``ValueError``; inside this block, where the scripts only parse and validate
    what the user gave, that is a user error. Other exception types pass unchanged.
    """
    try:
        yield
    except UserError:
        raise
    except ValueError as e:
        raise ConfigError(str(e)) from e


def check_out_dir(out: str | os.PathLike, overwrite: bool = False, flag: str = "--out") -> Path:
    """Check that ``out`` can be this run's folder, writing nothing; returns it as a ``Path``.

    Raises:
        OutputDirError: if ``out`` is empty text, an existing file, lies under a file, is
            not writable, or is a non-empty folder and ``overwrite`` is false (or is true
            but the folder holds no :data:`RUN_MARKER`, or is the working directory or
            one of its parents).
    """
    text = os.fspath(out)
    if not text.strip():
        raise OutputDirError(f"{flag} is empty ({text!r}); give the run folder, e.g. {flag} runs/x")
    path = Path(text).expanduser()
    if path.exists() and not path.is_dir():
        raise OutputDirError(f"{flag} {text!r} is an existing file, not a folder")
    anchor = path
    while not anchor.exists():
        if anchor.is_symlink():
            raise OutputDirError(f"{flag} {text!r}: {str(anchor)!r} is a dangling symbolic link")
        anchor = anchor.parent
    if not anchor.is_dir():
        raise OutputDirError(f"{flag} {text!r} lies under {str(anchor)!r}, which is a file")
    if not _writable(anchor):
        raise OutputDirError(f"{flag} {text!r}: {str(anchor)!r} is not writable")
    if path.is_dir() and any(path.iterdir()):
        if not overwrite:
            raise OutputDirError(f"{flag} {text!r} already holds files (an earlier run?); choose another folder or "
                                 "pass --overwrite to replace it")
        resolved, cwd = path.resolve(), Path.cwd().resolve()
        if resolved == cwd or resolved in cwd.parents:
            raise OutputDirError(f"--overwrite refuses to empty {text!r}: it is the working directory or above it")
        if not (path / RUN_MARKER).is_file():
            raise OutputDirError(f"--overwrite refuses to empty {text!r}: it holds no {RUN_MARKER}, so it is not a "
                                 "run folder of these scripts")
    return path


def _writable(folder: Path) -> bool:
    """Whether a folder can be created in ``folder`` (tried: ``os.access`` says yes to root
    on file systems that still refuse, such as ``/proc``); the probe is removed at once."""
    if not os.access(folder, os.W_OK | os.X_OK):
        return False
    try:
        probe = tempfile.mkdtemp(prefix=".write-probe-", dir=folder)
    except OSError:
        return False
    os.rmdir(probe)
    return True


def prepare_out_dir(path: Path, overwrite: bool = False) -> Path:
    """Create ``path`` (already checked by :func:`check_out_dir`); with ``overwrite``, empty it first."""
    if overwrite and path.is_dir() and any(path.iterdir()):
        shutil.rmtree(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputDirError(f"cannot create run folder {str(path)!r}: {e.strerror or e}") from e
    return path


def config_default(config: str | os.PathLike, key: str, fallback: str = "unset") -> str:
    """``key``'s value in the YAML file ``config`` (relative paths: the repository root), as
    text for ``--help``; ``fallback`` if the file or key is missing."""
    import yaml

    path = Path(config)
    if not path.is_absolute():
        path = Path(__file__).resolve().parents[1] / path
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError):
        return fallback
    value = data.get(key, fallback) if isinstance(data, dict) else fallback
    return {True: "on", False: "off"}.get(value, value) if isinstance(value, bool) else str(value)
