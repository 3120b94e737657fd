"""Mutation testing of the shield's formulas: do the tests fail when the maths is wrong?

Each *mutant* is one deliberate wrong edit of a formula: a term dropped, halved, or its sign
flipped. The script applies the mutants one at a time to a private copy of the repository
(``git ls-files`` copied into a temporary directory: the working tree is never edited, so it
is safe while other people run tests or merge), runs the test files relevant to the mutated
file with ``PYTHONPATH`` set to the copy, and reports each mutant as

* ``killed``: a test failed (what we want);
* ``survived``: every test passed (the suite cannot see this wrong formula);
* ``timeout``: the tests ran past ``--timeout`` (counted apart; usually a solver loop);
* ``equivalent``: listed in ``[[equivalent]]`` of ``tools/mutants.toml`` with the reason it
  cannot change the maths (e.g. halving a finite-difference step); not run;
* ``error``: the mutant could not be applied (its snippet is no longer in the file, e.g. after
  a refactor) or the mutated module does not import.

Mutants come from two sources.

``--auto`` (default on): generated from the syntax tree of the functions listed in
:data:`AUTO_TARGETS` (the formula code of ``safety/barriers.py`` and ``ibvs_geometry/``),
with these operators, each applied to one node at a time:

* ``a + b`` / ``a - b``: flip the operator; drop either operand;
* a product or quotient (the outermost of a chain): halve it;
* ``-x``: drop the minus;
* an entry assigned into an array (``M[...] = v``, ``M[...] += v``): flip its sign, halve it,
  and for ``+=`` / ``-=`` flip the operator;
* an element of an ``np.array([...])`` literal: flip its sign.

Conditions, indices, ``raise`` statements and error messages are never mutated.

``tools/mutants.toml``: a hand-written list (file, exact source snippet, replacement, why)
for code the generator does not cover, in particular ``safety/_kernels.py``, whose numba
kernels recompile for every mutant (20-60 s each): that list is short and focused on the
formula code (block values, gradients, curvatures). A snippet that is not found exactly once
is reported as ``error``, never silently skipped.

Usage (from the repository root)::

    python tools/mutate.py                      # every mutant, table + mutation_report.json
    python tools/mutate.py --only barriers      # mutants whose file (or function) contains "barriers"
    python tools/mutate.py --list               # print the mutants, run nothing
    python tools/mutate.py --no-auto --toml tools/mutants.toml --json out.json
    python tools/mutate.py --rerun mutation_report.json   # only last run's survivors

The exit status is 0 when no mutant survived or errored, 1 otherwise.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: Functions whose formulas ``--auto`` mutates, per file.
AUTO_TARGETS: dict[str, tuple[str, ...]] = {
    "safety/barriers.py": (
        "obstacle_radius_terms",
        "_drift_terms",
        "_capped_terms",
        "barrier_terms",
        "barrier_values",
        "_cbc_from_terms",
        "confidence_halfwidth",
        "disc_confidence_radius",
        "fov_quantile_shift",
        "_fov_arrays",
        "_prcbc_from_terms",
        "_tight_from_terms",
        "_radius_gradients",
        "robust_coefficients",
    ),
    "ibvs_geometry/camera.py": ("project_points", "normalized_to_pixels", "pixels_to_normalized"),
    "ibvs_geometry/capsule.py": ("closest_unchecked", "capsule_sphere_distance", "capsule_sphere_distance_rate"),
    "occlusion_ibvs_env/puma.py": ("camera_jacobian_derivatives", "sigma_min_and_gradient", "camera_capsule_local"),
    "ibvs_geometry/interaction.py": (
        "point_velocity_camera",
        "point_interaction_matrix",
        "interaction_matrix_gradients",
        "radius_interaction_row",
    ),
    "ibvs_geometry/sphere.py": (
        "_cone_terms",
        "sphere_image_radius",
        "cone_radius_interaction_row",
        "segment_sphere_occluded",
        "min_feature_obstacle_distance",
    ),
}

#: Test files run for a mutant of each file (prefix match on the path), fastest and most
#: targeted first: pytest stops at the first failure (``-x``).
TESTS_FOR: dict[str, tuple[str, ...]] = {
    "safety/barriers.py": ("tests/test_safety_barriers.py", "tests/test_safety_reference.py",
                           "tests/test_safety_multi.py"),
    "ibvs_geometry/": ("tests/test_geometry.py", "tests/test_safety_barriers.py"),
    "ibvs_geometry/capsule.py": ("tests/test_capsule.py", "tests/test_env_arm.py"),
    "occlusion_ibvs_env/puma.py": ("tests/test_env_arm.py", "tests/test_env_kinematics.py"),
    "occlusion_ibvs_env/_vector_kernels.py": ("tests/test_env_compiled_step.py", "tests/test_env_vector.py"),
    "safety/_kernels.py": ("tests/test_safety_solver.py", "tests/test_safety_reference.py"),
    "safety/_arm_kernels.py": ("tests/test_safety_joint_compiled.py", "tests/test_safety_joint.py",
                               "tests/test_safety_wrapper_joint.py"),
    "safety/": ("tests/test_safety_barriers.py", "tests/test_safety_solver.py", "tests/test_safety_reference.py"),
}

#: Pytest options for every run: stop at the first failure, no cache, quiet; the slow
#: marker is excluded (those tests are for the nightly run, the mutants must be quick).
PYTEST_ARGS = ("-x", "-q", "-p", "no:cacheprovider", "-m", "not slow", "--no-header")


@dataclass
class Mutant:
    """One wrong edit: replace the exact ``find`` text (once) in ``file`` by ``replace``."""

    file: str
    find: str
    replace: str
    why: str
    line: int = 0
    function: str = ""
    source: str = "auto"
    tests: tuple[str, ...] = ()
    status: str = "pending"
    detail: str = ""
    seconds: float = 0.0


@dataclass
class _Edit:
    start: int  # character offsets into the file text
    end: int
    text: str
    why: str
    line: int
    function: str


# --------------------------------------------------------------------------- generation
def _offsets(text: str) -> list[int]:
    """Character offset of the start of every line (1-based line numbers index it)."""
    out = [0, 0]
    for line in text.splitlines(keepends=True):
        out.append(out[-1] + len(line))
    return out


def _span(node: ast.AST, lines: list[int]) -> tuple[int, int]:
    return lines[node.lineno] + node.col_offset, lines[node.end_lineno] + node.end_col_offset


class _Generator(ast.NodeVisitor):
    """Collect the edits of :data:`AUTO_TARGETS`' operators in one function."""

    def __init__(self, text: str, lines: list[int], function: str):
        self.text = text
        self.lines = lines
        self.function = function
        self.edits: list[_Edit] = []
        self._parents: list[ast.AST] = []

    def src(self, node: ast.AST) -> str:
        a, b = _span(node, self.lines)
        return self.text[a:b]

    def add(self, node: ast.AST, new: str, why: str) -> None:
        a, b = _span(node, self.lines)
        self.edits.append(_Edit(a, b, new, why, node.lineno, self.function))

    def generic_visit(self, node):
        self._parents.append(node)
        super().generic_visit(node)
        self._parents.pop()

    # never mutate conditions, indices, errors, messages or docstrings
    def visit_If(self, node):
        self._parents.append(node)
        for stmt in node.body + node.orelse:
            self.visit(stmt)
        self._parents.pop()

    def visit_While(self, node):
        self.visit_If(node)

    def visit_Compare(self, node):
        return

    def visit_Raise(self, node):
        return

    def visit_Assert(self, node):
        return

    def visit_JoinedStr(self, node):
        return

    def visit_Subscript(self, node):
        self._parents.append(node)
        self.visit(node.value)  # the indexed expression, not the index
        self._parents.pop()

    def visit_IfExp(self, node):
        self._parents.append(node)
        self.visit(node.body)
        self.visit(node.orelse)
        self._parents.pop()

    def visit_Call(self, node):
        # arguments, not the callee; keyword arguments are options (e.g. model=), skipped
        self._parents.append(node)
        name = ast.unparse(node.func)
        if name in ("np.array", "numpy.array") and node.args and isinstance(node.args[0], (ast.List, ast.Tuple)):
            self._array_literal(node.args[0])
        for a in node.args:
            self.visit(a)
        self._parents.pop()

    def _array_literal(self, seq):
        for el in seq.elts:
            if isinstance(el, (ast.List, ast.Tuple)):
                self._array_literal(el)
            elif not (isinstance(el, ast.Constant) and el.value == 0):
                self.add(el, f"-({self.src(el)})", f"flip the sign of array entry `{self.src(el)}`")

    def visit_BinOp(self, node):
        left, right = self.src(node.left), self.src(node.right)
        whole = self.src(node)
        if isinstance(node.op, (ast.Add, ast.Sub)):
            flip = "-" if isinstance(node.op, ast.Add) else "+"
            self.add(node, f"(({left}) {flip} ({right}))", f"flip `{whole}` to `{flip}`")
            self.add(node, f"({left})", f"drop the term `{right}` from `{whole}`")
            minus = "" if isinstance(node.op, ast.Add) else "-"
            self.add(node, f"({minus}({right}))", f"drop the term `{left}` from `{whole}`")
        elif isinstance(node.op, (ast.Mult, ast.Div)):
            parent = self._parents[-1] if self._parents else None
            chained = isinstance(parent, ast.BinOp) and isinstance(parent.op, (ast.Mult, ast.Div))
            if not chained:
                self.add(node, f"(0.5 * ({whole}))", f"halve `{whole}`")
        self.generic_visit(node)

    def visit_UnaryOp(self, node):
        if isinstance(node.op, ast.USub) and not isinstance(node.operand, ast.Constant):
            self.add(node, f"({self.src(node.operand)})", f"drop the minus of `{self.src(node)}`")
        elif isinstance(node.op, ast.USub) and isinstance(node.operand, ast.Constant) and node.operand.value != 0:
            self.add(node, f"({self.src(node.operand)})", f"drop the minus of `{self.src(node)}`")
        self.generic_visit(node)

    def visit_Assign(self, node):
        if any(isinstance(t, ast.Subscript) for t in node.targets):
            v = self.src(node.value)
            if not (isinstance(node.value, ast.Constant) and node.value.value == 0):
                self.add(node.value, f"-({v})", f"flip the sign of the entry `{self.src(node.targets[0])} = {v}`")
                self.add(node.value, f"0.5 * ({v})", f"halve the entry `{self.src(node.targets[0])} = {v}`")
        self.visit(node.value)

    def visit_AugAssign(self, node):
        v = self.src(node.value)
        tgt = self.src(node.target)
        if isinstance(node.op, (ast.Add, ast.Sub)):
            flip = "-" if isinstance(node.op, ast.Add) else "+"
            a, _ = _span(node, self.lines)
            b = _span(node.value, self.lines)[1]
            old_op = "+" if flip == "-" else "-"
            self.edits.append(_Edit(a, b, f"{tgt} {flip}= {v}", f"flip `{tgt} {old_op}= ...` to `{flip}=`", node.lineno,
                                    self.function))
            self.add(node.value, f"0.5 * ({v})", f"halve the increment of `{tgt}`")
        self.visit(node.value)


def _function_nodes(tree: ast.Module, names) -> dict[str, ast.FunctionDef]:
    out = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef) and node.name in names:
            out[node.name] = node
    return out


def generate(file: str, functions, root: Path = ROOT) -> tuple[list[Mutant], list[str]]:
    """Auto mutants of ``functions`` in ``file``; also the names that were not found."""
    text = (root / file).read_text()
    tree = ast.parse(text)
    lines = _offsets(text)
    nodes = _function_nodes(tree, functions)
    missing = [f for f in functions if f not in nodes]
    mutants = []
    seen = set()
    for name in functions:
        if name not in nodes:
            continue
        gen = _Generator(text, lines, name)
        fn = nodes[name]
        body = fn.body
        if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
            body = body[1:]  # the docstring
        for stmt in body:
            gen.visit(stmt)
        for e in gen.edits:
            # the snippet is the whole source line(s) of the edit, widened by the lines
            # above it until it occurs once in the file
            first = e.line
            last = text.index("\n", e.end) if "\n" in text[e.end:] else len(text)
            while text.count(text[lines[first]:last]) > 1 and first > 1:
                first -= 1
            ls = lines[first]
            find = text[ls:last]
            new = text[ls:e.start] + e.text + text[e.end:last]
            key = (find, new)
            if key in seen or find == new:
                continue
            seen.add(key)
            mutants.append(Mutant(file=file, find=find, replace=new, why=e.why, line=e.line, function=name))
    return mutants, missing


def load_toml(path: Path) -> list[Mutant]:
    data = tomllib.loads(path.read_text())
    out = []
    for m in data.get("mutant", []):
        out.append(
            Mutant(
                file=m["file"], find=m["find"], replace=m["replace"], why=m["why"], source=path.name,
                tests=tuple(m.get("tests", ())), function=m.get("function", ""),
            )
        )
    return out


def load_equivalents(path: Path) -> list[dict]:
    """``[[equivalent]]`` entries of the TOML file: mutants known not to change the maths.

    Each has ``file``, ``contains`` (text the mutant's ``why`` must contain) and ``reason``.
    A matching mutant is reported as ``equivalent`` and not run.
    """
    if not path.exists():
        return []
    return tomllib.loads(path.read_text()).get("equivalent", [])


def _equivalent(m: Mutant, equivalents: list[dict]) -> str | None:
    for e in equivalents:
        if e["file"] == m.file and e["contains"] in m.why and e.get("function", m.function) == m.function:
            return e["reason"]
    return None


def tests_for(m: Mutant) -> tuple[str, ...]:
    if m.tests:
        return m.tests
    best = max((k for k in TESTS_FOR if m.file.startswith(k)), key=len, default=None)
    if best is None:
        raise SystemExit(f"no test files mapped for {m.file}; add it to TESTS_FOR")
    return TESTS_FOR[best]


# --------------------------------------------------------------------------- running
def copy_repo(dest: Path) -> None:
    """Copy the tracked and untracked-but-not-ignored files (no .git, no venv)."""
    files = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"],
        cwd=ROOT, check=True, capture_output=True,
    ).stdout.decode().split("\0")
    for f in files:
        if not f:
            continue
        src = ROOT / f
        if not src.is_file():
            continue
        dst = dest / f
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dst)


def run_tests(copy: Path, tests, timeout: float, python: str) -> tuple[str, str]:
    env = dict(os.environ, PYTHONPATH=str(copy), OMP_NUM_THREADS="1", PYTHONDONTWRITEBYTECODE="1")
    cmd = [python, "-m", "pytest", *PYTEST_ARGS, *tests]
    try:
        p = subprocess.run(cmd, cwd=copy, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return "timeout", f"tests ran past {timeout:.0f} s"
    tail = (p.stdout + p.stderr).strip().splitlines()
    last = tail[-1] if tail else ""
    if p.returncode == 0:
        return "passed", last
    if p.returncode == 1:
        failed = [ln for ln in tail if ln.startswith(("FAILED", "ERROR"))]
        return "failed", (failed[0] if failed else last)[:300]
    return "error", f"pytest exit {p.returncode}: {last}"[:300]


#: Third-party modules imported once by the parent in ``--fork`` mode (they dominate a
#: test run's start-up: scipy.stats, cvxpy and numba take 4-6 s each on a loaded machine).
WARM_MODULES = ("numpy", "scipy.stats", "numba", "gymnasium", "pytest", "cvxpy", "clarabel")


def warm_up(copy: Path) -> None:
    """Import the heavy modules and the *unmutated* compiled kernels in this process.

    Forked children then start with them loaded. Every module of the project except
    ``safety._kernels`` is dropped again from ``sys.modules`` so each child imports the
    mutated sources afresh; ``safety._kernels`` (numba) stays, unless the mutant is in it.
    """
    import importlib

    sys.dont_write_bytecode = True
    sys.path.insert(0, str(copy))
    os.chdir(copy)
    for name in WARM_MODULES:
        try:
            importlib.import_module(name)
        except ImportError:
            pass
    importlib.import_module("safety._kernels")
    _purge(keep_kernels=True)


def _purge(keep_kernels: bool) -> None:
    for name in list(sys.modules):
        top = name.split(".")[0]
        if top in ("safety", "ibvs_geometry", "occlusion_ibvs_env", "agents", "tests"):
            if keep_kernels and name == "safety._kernels":
                continue
            del sys.modules[name]


def run_forked(copy: Path, tests, timeout: float, fresh_kernels: bool) -> tuple[str, str]:
    """:func:`run_tests` in a forked child of the warmed-up process."""
    import signal

    out = copy.parent / "pytest.out"
    pid = os.fork()
    if pid == 0:  # child
        try:
            fd = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
            os.dup2(fd, 1)
            os.dup2(fd, 2)
            _purge(keep_kernels=not fresh_kernels)
            import pytest

            rc = pytest.main([*PYTEST_ARGS, *tests])
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(int(rc))
        except BaseException:  # noqa: BLE001 - report anything as an error exit
            import traceback

            traceback.print_exc()
            sys.stderr.flush()
            os._exit(3)
    t0 = time.perf_counter()
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        if time.perf_counter() - t0 > timeout:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            return "timeout", f"tests ran past {timeout:.0f} s"
        time.sleep(0.05)
    rc = os.waitstatus_to_exitcode(status)
    tail = out.read_text(errors="replace").strip().splitlines()
    last = tail[-1] if tail else ""
    if rc == 0:
        return "passed", last
    if rc == 1:
        failed = [ln for ln in tail if ln.startswith(("FAILED", "ERROR"))]
        return "failed", (failed[0] if failed else last)[:300]
    return "error", f"pytest exit {rc}: {last}"[:300]


def apply(copy: Path, m: Mutant):
    """Write the mutated file into the copy; returns what :func:`restore` needs, or None
    (error: the snippet is not in the file exactly once)."""
    path = copy / m.file
    text = path.read_text()
    n = text.count(m.find)
    if n != 1:
        m.status = "error"
        m.detail = f"snippet found {n} times in {m.file} (refactored?): {m.find.strip()[:80]!r}"
        return None
    st = path.stat()
    path.write_text(text.replace(m.find, m.replace, 1))
    return text, st.st_mtime_ns


def restore(copy: Path, m: Mutant, saved) -> None:
    """Write the original text back with its original modification time (numba's cache
    and Python's import system key on it)."""
    text, mtime_ns = saved
    path = copy / m.file
    path.write_text(text)
    os.utime(path, ns=(mtime_ns, mtime_ns))


def main(argv=None) -> int:  # noqa: C901 - a flat command line: parse, select, run, report
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--toml", type=Path, default=ROOT / "tools" / "mutants.toml", help="hand-written mutants")
    ap.add_argument("--no-auto", action="store_true", help="only the TOML mutants")
    ap.add_argument("--no-toml", action="store_true", help="only the generated mutants")
    ap.add_argument("--only", default="", help="keep mutants whose file or function contains this text")
    ap.add_argument("--json", type=Path, default=Path("mutation_report.json"), help="report file")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per mutant")
    ap.add_argument("--list", action="store_true", help="print the mutants and exit")
    ap.add_argument(
        "--rerun", type=Path, default=None,
        help="a previous JSON report: run only the mutants that were not killed there",
    )
    ap.add_argument("--python", default=sys.executable)
    ap.add_argument(
        "--no-fork", action="store_true",
        help="run every mutant's tests in a fresh interpreter (slower; default: forked children of a warm process)",
    )
    args = ap.parse_args(argv)

    mutants: list[Mutant] = []
    problems = []
    if not args.no_auto:
        for file, funcs in AUTO_TARGETS.items():
            ms, missing = generate(file, funcs)
            mutants += ms
            problems += [f"{file}: function {f!r} not found (refactored? update AUTO_TARGETS)" for f in missing]
    if not args.no_toml and args.toml.exists():
        mutants += load_toml(args.toml)
    mutants = [m for m in mutants if args.only in m.file or args.only in m.function]
    if args.rerun is not None:
        old = json.loads(args.rerun.read_text())["mutants"]
        keep = {(o["file"], o["function"], o["line"], o["why"]) for o in old if o["status"] != "killed"}
        mutants = [m for m in mutants if (m.file, m.function, m.line, m.why) in keep]
    # the equivalence list applies to every mutant, generated ones too, even with --no-toml
    equivalents = load_equivalents(args.toml) if args.toml.exists() else []
    for m in mutants:
        reason = _equivalent(m, equivalents)
        if reason is not None:
            m.status = "equivalent"
            m.detail = reason
    for p in problems:
        print("ERROR:", p)
    if args.list:
        for i, m in enumerate(mutants):
            print(f"{i:4d} {m.file}:{m.line} [{m.function}] {m.why}")
        print(f"{len(mutants)} mutants")
        return 0

    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="mutate-") as tmp:
        copy = Path(tmp) / "repo"
        copy_repo(copy)
        cwd = os.getcwd()
        args.json = args.json if args.json.is_absolute() else Path(cwd) / args.json
        groups = sorted({tests_for(m) for m in mutants if m.status != "equivalent"})
        for tests in groups:  # the unmutated code must pass (this also fills the numba cache)
            status, detail = run_tests(copy, tests, args.timeout, args.python)
            if status != "passed":
                print(f"baseline failed for {tests}: {detail}")
                return 2
        if not args.no_fork:
            warm_up(copy)

        def run(m):
            if args.no_fork:
                return run_tests(copy, tests_for(m), args.timeout, args.python)
            return run_forked(copy, tests_for(m), args.timeout, fresh_kernels=m.file == "safety/_kernels.py")

        for i, m in enumerate(mutants):
            if m.status == "equivalent":
                print(f"[{i + 1}/{len(mutants)}] equivalent {m.file}:{m.line} {m.why} ({m.detail})", flush=True)
                continue
            saved = apply(copy, m)
            if saved is not None:
                t0 = time.perf_counter()
                status, detail = run(m)
                m.seconds = time.perf_counter() - t0
                restore(copy, m, saved)
                m.status = {"failed": "killed", "passed": "survived"}.get(status, status)
                m.detail = detail
            print(f"[{i + 1}/{len(mutants)}] {m.status:8s} {m.seconds:5.1f}s {m.file}:{m.line} {m.why}", flush=True)
        os.chdir(cwd)

    counts = {s: sum(m.status == s for m in mutants) for s in ("killed", "survived", "equivalent", "timeout", "error")}
    print()
    print(f"{'status':9s} {'file:line':34s} {'function':28s} mutant")
    for m in mutants:
        if m.status != "killed":
            print(f"{m.status:10s} {m.file + ':' + str(m.line):34s} {m.function:28s} {m.why}")
            if m.status in ("equivalent", "error"):
                print(f"{'':10s} -> {m.detail}")
    print(
        f"\n{len(mutants)} mutants: {counts['killed']} killed, {counts['survived']} survived, "
        f"{counts['equivalent']} equivalent (not run), {counts['timeout']} timeout, {counts['error']} error "
        f"({time.perf_counter() - t_start:.0f} s)"
    )
    report = {"counts": counts, "problems": problems, "mutants": [asdict(m) for m in mutants]}
    args.json.write_text(json.dumps(report, indent=1))
    print(f"report: {args.json}")
    return 0 if counts["survived"] == counts["error"] == 0 and not problems else 1


if __name__ == "__main__":
    sys.exit(main())
