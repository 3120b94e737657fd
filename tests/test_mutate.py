"""tools/mutate.py: the mutant generator and the snippet check (the mutation run itself is
a maintenance command, not part of the suite: ``python tools/mutate.py``)."""

from __future__ import annotations

import ast
import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def mutate():
    spec = importlib.util.spec_from_file_location("mutate", ROOT / "tools" / "mutate.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["mutate"] = mod  # (dataclasses look their module up)
    spec.loader.exec_module(mod)
    return mod


def test_generator_drops_halves_and_flips_terms(mutate, tmp_path):
    (tmp_path / "toy.py").write_text(
        "import numpy as np\n\n\n"
        "def f(a, b, M):\n"
        '    """doc"""\n'
        "    if a > 0:\n"
        "        M[0, 1] = -b\n"
        "    return 2.0 * a - b\n\n\n"
        "def g(a):\n"
        "    return np.array([a, 0.0, -a])\n"
    )
    mutants, missing = mutate.generate("toy.py", ("f", "g", "h"), root=tmp_path)
    assert missing == ["h"]
    new = {m.replace.strip() for m in mutants}
    assert "return ((2.0 * a) + (b))" in new  # sign flip
    assert "return (2.0 * a)" in new and "return (-(b))" in new  # each term dropped
    assert "return (0.5 * (2.0 * a)) - b" in new  # halved
    assert "M[0, 1] = -(-b)" in new and "M[0, 1] = 0.5 * (-b)" in new and "M[0, 1] = (b)" in new
    assert "return np.array([-(a), 0.0, -a])" in new and "return np.array([a, 0.0, -(-a)])" in new
    assert all(("a > 0" in m.find) == ("a > 0" in m.replace) for m in mutants)  # conditions untouched
    text = (tmp_path / "toy.py").read_text()
    for m in mutants:
        assert text.count(m.find) == 1
        ast.parse(text.replace(m.find, m.replace))  # every mutant is valid Python


def test_a_missing_snippet_is_an_error_not_a_skip(mutate, tmp_path):
    (tmp_path / "x.py").write_text("a = 1\n")
    m = mutate.Mutant(file="x.py", find="b = 2", replace="b = 3", why="test")
    assert mutate.apply(tmp_path, m) is None
    assert m.status == "error" and "found 0 times" in m.detail


def test_auto_targets_exist_and_give_unique_snippets(mutate):
    total = 0
    for file, funcs in mutate.AUTO_TARGETS.items():
        mutants, missing = mutate.generate(file, funcs)
        assert missing == [], f"{file}: {missing} not found; update AUTO_TARGETS"
        text = (ROOT / file).read_text()
        for m in mutants:
            assert text.count(m.find) == 1, m.find
        total += len(mutants)
    assert total > 300
