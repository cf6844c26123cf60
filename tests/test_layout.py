"""The house rules of the package layout (issue 9), checked on the source itself:
no module over 800 lines, no import cycle, no private name imported from another subpackage,
argparse only under lenscal/cli, matplotlib only in lenscal/report/figures, and progress bars,
thread limits and image types each defined in one place."""
import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "src" / "lenscal"


def _modules():
    """{dotted module name: (path, package parts)} of every module of the package."""
    out = {}
    for f in sorted(ROOT.rglob("*.py")):
        parts = list(f.relative_to(ROOT.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
            pkg = parts
        else:
            pkg = parts[:-1]
        out[".".join(parts)] = (f, pkg)
    return out


MODULES = _modules()


def _subpackage(module):
    parts = module.split(".")
    if len(parts) >= 2 and (ROOT / parts[1]).is_dir():
        return parts[1]
    return "<top>"


def _imports():
    """Every ``from ... import`` of lenscal code: (importer, imported module, name, at module level)."""
    rows = []
    for mod, (f, pkg) in MODULES.items():
        tree = ast.parse(f.read_text(encoding="utf-8"))
        top = {id(n) for n in tree.body}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = pkg[: len(pkg) - (node.level - 1)]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                if not target.startswith("lenscal"):
                    continue
                for a in node.names:
                    rows.append((mod, target, a.name, id(node) in top))
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith("lenscal"):
                        rows.append((mod, a.name, None, id(node) in top))
    return rows


IMPORTS = _imports()


def _graph(include_lazy):
    edges = {}
    for mod, target, name, top in IMPORTS:
        if not (top or include_lazy):
            continue
        dest = f"{target}.{name}" if name and f"{target}.{name}" in MODULES else target
        # a package importing its own submodules (its __init__) is not a cycle of the design
        if dest != mod and not dest.startswith(mod + "."):
            edges.setdefault(mod, set()).add(dest)
    return edges


def _cycles(edges):
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in list(edges):
        if v not in index:
            visit(v)
    return out


def test_every_module_has_at_most_800_lines():
    long = {m: n for m, (f, _) in MODULES.items() if (n := len(f.read_text(encoding="utf-8").splitlines())) > 800}
    assert not long, long


@pytest.mark.parametrize("include_lazy", [False, True], ids=["module level", "with imports inside functions"])
def test_no_import_cycle(include_lazy):
    assert _cycles(_graph(include_lazy)) == []


def test_the_cycle_finder_finds_cycles():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_private_name_imported_from_another_subpackage():
    bad = [(mod, target, name) for mod, target, name, _ in IMPORTS
           if name and name.startswith("_") and not name.startswith("__") and f"{target}.{name}" not in MODULES
           and _subpackage(target) != _subpackage(mod)]
    assert not bad, bad


def _sources_importing(pattern):
    rx = re.compile(pattern, re.M)
    return sorted(str(f.relative_to(ROOT)) for f, _ in MODULES.values() if rx.search(f.read_text(encoding="utf-8")))


def test_argparse_only_in_the_cli():
    assert all(p.startswith("cli/") for p in _sources_importing(r"^\s*import argparse|^\s*from argparse")), \
        _sources_importing(r"^\s*import argparse")


def test_matplotlib_only_in_the_report_figures():
    assert _sources_importing(r"^\s*(from|import) matplotlib") == ["report/figures.py"]


def test_progress_thread_limits_and_image_types_defined_once():
    assert _sources_importing(r"^\s*from tqdm|^\s*import tqdm") == ["_runtime.py"]
    assert _sources_importing(r"^\s*from threadpoolctl|^\s*import threadpoolctl") == ["_runtime.py"]
    assert _sources_importing(r"setNumThreads") == ["_runtime.py"]
    assert _sources_importing(r"\"\.jpe?g\"") == ["images.py"]


def test_one_method_registry():
    from lenscal.evaluation.crossval import resolve_method
    from lenscal.experiments.trials import _method_table
    from lenscal.methods import METHODS
    assert _method_table() == METHODS
    assert {n: resolve_method(n)[1] for n in METHODS} == METHODS
    # no other module keeps a table of methods of its own
    assert _sources_importing(r"^\s*(METHODS|BASELINES)\s*=") == ["methods/registry.py"]
