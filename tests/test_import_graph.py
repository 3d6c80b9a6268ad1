"""No library module imports a module that imports it back (directly or through others); each module's
imports fit its one job; no module but program_cache jits."""

import ast
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent / "sensorimotor_jax"
PACKAGE = "sensorimotor_jax"


def _imports() -> dict[str, set[str]]:
    graph = {}
    for path in ROOT.rglob("*.py"):
        name = ".".join((PACKAGE, *path.relative_to(ROOT).with_suffix("").parts)).removesuffix(".__init__")
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith(PACKAGE):
                deps.add(node.module)
                deps |= {f"{node.module}.{a.name}" for a in node.names}  # `from pkg import module`
            elif isinstance(node, ast.Import):
                deps |= {a.name for a in node.names if a.name.startswith(PACKAGE)}
        graph[name] = deps
    # The package's __init__ re-exports everything; modules import from their own modules, not from it.
    return {m: {d for d in deps if d in graph and d not in (m, PACKAGE)} for m, deps in graph.items()}


def _cycle_through(graph, start):
    stack, seen = [(start, (start,))], set()
    while stack:
        node, path = stack.pop()
        for nxt in graph[node]:
            if nxt == start:
                return path + (start,)
            if nxt not in seen:
                seen.add(nxt)
                stack.append((nxt, path + (nxt,)))
    return None


def test_no_import_cycles():
    graph = _imports()
    assert len(graph) > 10
    cycles = [c for m in graph if m != PACKAGE and (c := _cycle_through(graph, m))]
    assert not cycles, cycles


def test_the_detector_finds_a_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycle_through(graph, "a") == ("a", "b", "c", "a")
    assert _cycle_through(graph, "d") is None


def test_library_modules_do_not_import_the_package_root():
    for path in ROOT.rglob("*.py"):
        if path.name == "__init__.py" and path.parent == ROOT:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module == PACKAGE:
                names = {a.name for a in node.names}
                assert names <= {p.stem for p in ROOT.iterdir()}, (path, names)  # only submodules


# --------------------------------------------------------------------- the counting package's seams
COUNTING = {"counts", "count_checks", "streaming", "counts_store"}  # private names pass between these only
COUNT_TYPES = {"StreamedCounts", "CountsState", "SpoolState", "DenseCounts"}
SOURCES = [ROOT, ROOT.parent / "benchmarks", ROOT.parent / "experiments"]


def _counting_module(name: str | None) -> bool:
    return bool(name) and name.startswith(f"{PACKAGE}.") and name.split(".")[1] in COUNTING


def _seam_violations(source: str) -> list[str]:
    """Private names taken from the counting modules, and isinstance tests on a count type."""
    tree = ast.parse(source)
    aliases, found = set(), []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and _counting_module(node.module):
            found += [f"from {node.module} import {a.name}" for a in node.names if a.name.startswith("_")]
        if isinstance(node, ast.ImportFrom) and node.module == PACKAGE:
            aliases |= {a.asname or a.name for a in node.names if a.name in COUNTING}
        if isinstance(node, ast.Import):
            aliases |= {a.asname for a in node.names if a.asname and _counting_module(a.name)}
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                and node.attr.startswith("_") and not node.attr.startswith("__")):
            found.append(f"{node.value.id}.{node.attr}")
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "isinstance":
            names = {n.id if isinstance(n, ast.Name) else n.attr for n in ast.walk(node.args[1])
                     if isinstance(n, ast.Name | ast.Attribute)} if len(node.args) == 2 else set()
            found += [f"isinstance(..., {n})" for n in sorted(names & COUNT_TYPES)]
    return found


def test_nothing_outside_the_counting_modules_reads_their_private_names_or_checks_count_types():
    bad = {}
    for path in (p for root in SOURCES for p in root.rglob("*.py")):
        if path.parent == ROOT and path.stem in COUNTING:
            continue
        if found := _seam_violations(path.read_text()):
            bad[str(path.relative_to(ROOT.parent))] = found
    assert not bad, bad


def test_the_seam_detector_finds_each_kind_of_violation():
    assert _seam_violations("from sensorimotor_jax.counts import _as_sizes, counter") == [
        "from sensorimotor_jax.counts import _as_sizes"]
    assert _seam_violations("from sensorimotor_jax import counts as c\nc._add_batch(1)\nc.__name__") == [
        "c._add_batch"]
    assert _seam_violations("import sensorimotor_jax.streaming as s\ns._naming") == ["s._naming"]
    assert _seam_violations("isinstance(x, (np.ndarray, streaming.StreamedCounts))") == [
        "isinstance(..., StreamedCounts)"]
    assert _seam_violations("isinstance(x, SpoolState)\nisinstance(x, np.ndarray)") == ["isinstance(..., SpoolState)"]
    assert _seam_violations("from sensorimotor_jax.count_checks import as_sizes\nisinstance(x, tuple)") == []


def test_no_library_module_dispatches_on_a_backend_name():
    names = {"numba", "onehot", "scatter"}
    for path in ROOT.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Compare):
                consts = {n.value for n in ast.walk(node) if isinstance(n, ast.Constant) and isinstance(n.value, str)}
                assert not consts & names, (path.name, node.lineno, consts & names)


# --------------------------------------------------------------------- one module per job
def _loads_optax(code: str) -> bool:
    env = {**os.environ, "PYTHONPATH": str(ROOT.parent), "JAX_PLATFORMS": "cpu", "MPLBACKEND": "Agg"}
    out = subprocess.run([sys.executable, "-c", f"import sys\n{code}\nprint('optax' in sys.modules)"], env=env,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout.split()[-1] == "True"


def test_the_scores_and_the_plots_do_not_load_optax():
    """Only the continuity map's stress fit uses optax; the package, its scores and plots load without it."""
    assert not _loads_optax("import sensorimotor_jax.map_scores, sensorimotor_jax.plots")
    assert _loads_optax("import numpy as np\nfrom sensorimotor_jax.map_continuity import embed_distance\n"
                        "embed_distance(1.0 - np.eye(3), steps=1)")


def test_the_plots_import_the_scores_not_the_maps():
    deps = _imports()
    assert f"{PACKAGE}.map_scores" in deps[f"{PACKAGE}.plots"]
    assert not deps[f"{PACKAGE}.plots"] & {f"{PACKAGE}.map_structure", f"{PACKAGE}.map_continuity"}
    assert not deps[f"{PACKAGE}.map_scores"]  # NumPy alone


# --------------------------------------------------------------------- the jit rule
def _jit_calls(source: str) -> list[int]:
    """Lines that use ``jax.jit`` or a ``jit`` imported from jax (as a call, decorator or partial's argument)."""
    tree = ast.parse(source)
    names = {a.asname or a.name for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)
             and (node.module or "").split(".")[0] == "jax" for a in node.names if a.name == "jit"}
    return sorted(node.lineno for node in ast.walk(tree)
                  if (isinstance(node, ast.Attribute) and node.attr == "jit" and isinstance(node.value, ast.Name)
                      and node.value.id == "jax") or (isinstance(node, ast.Name) and node.id in names))


def test_no_module_but_program_cache_jits():
    """Every program is compiled through program_cache.stage: no other module uses jax.jit."""
    bad = {path.name: lines for path in ROOT.rglob("*.py") if path.name != "program_cache.py"
           and (lines := _jit_calls(path.read_text()))}
    assert not bad, bad
    assert _jit_calls((ROOT / "program_cache.py").read_text())  # the detector sees the one place that does


def test_the_jit_detector_finds_each_form():
    assert _jit_calls("import jax\n@jax.jit\ndef f(x): ...") == [2]
    partial = "import functools, jax\n@functools.partial(jax.jit, static_argnames='n')\ndef f(x, n): ..."
    assert _jit_calls(partial) == [2]
    assert _jit_calls("from jax import jit as j\ny = j(f)(1)") == [2]
    assert _jit_calls("import jax\ny = jax.device_put(x)\n# jax.jit in a comment\ns = 'jax.jit'") == []
