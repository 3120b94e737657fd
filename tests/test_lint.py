"""The code passes ruff (pyflakes, pycodestyle, bugbear, McCabe complexity <= 15).

The rules and the justified exceptions are in ``pyproject.toml`` (``[tool.ruff]``); a
``# noqa`` in the code says why at the line it applies to.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _ruff() -> list[str]:
    exe = shutil.which("ruff", path=str(Path(sys.executable).parent)) or shutil.which("ruff")
    if exe is None:
        pytest.fail("ruff is not installed: it is part of the test extras (pip install -e '.[test]')")
    return [exe]


def test_ruff_check_is_clean():
    proc = subprocess.run([*_ruff(), "check", "--no-cache", "--output-format", "concise", str(ROOT)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_ruff_enforces_a_complexity_limit():
    """The config really selects the McCabe rule with a limit (a config that lost it would pass)."""
    import tomllib

    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["ruff"]["lint"]
    assert "C90" in cfg["select"] and 0 < cfg["mccabe"]["max-complexity"] <= 15
