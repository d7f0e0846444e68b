"""The architecture as facts: the layers of `.importlinter` hold (no upward import), no two
modules or sibling packages import each other in a circle, and no module is over 500 lines
(the estimator's entry file under 300)."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

import grimp
import pytest
from importlinter.application.use_cases import lint_imports
from importlinter.configuration import configure

ROOT = Path(__file__).resolve().parent.parent
MAX_LINES = 500
ENTRY = ROOT / "fgloc" / "estimator" / "frontend.py"  # what every record passes first
MAX_ENTRY_LINES = 300


@pytest.fixture(scope="module")
def graph() -> grimp.ImportGraph:
    return grimp.build_graph("fgloc", "factors")


def _cycles(nodes: Iterable[str], succ: Callable[[str], Iterable[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []
    for root in nodes:
        if root in index:
            continue
        work = [(root, iter(sorted(succ(root))))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(succ(w)))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    found.append(sorted(comp))
    return found


def test_the_layers_hold(capsys: pytest.CaptureFixture[str]) -> None:
    configure()
    kept = lint_imports(config_filename=str(ROOT / ".importlinter"), no_logo=True, cache_dir=None)
    assert kept, "an upward import: " + capsys.readouterr().out[-3000:]


def test_no_module_imports_itself_in_a_circle(graph: grimp.ImportGraph) -> None:
    modules = sorted(graph.modules)
    assert _cycles(modules, graph.find_modules_directly_imported_by) == []


def test_no_two_packages_import_each_other_in_a_circle(graph: grimp.ImportGraph) -> None:
    def package(m: str) -> str:
        return m if graph.find_children(m) else m.rpartition(".")[0] or m

    packages = sorted({package(m) for m in graph.modules})
    edges: dict[str, set[str]] = {p: set() for p in packages}
    for m in graph.modules:
        for t in graph.find_modules_directly_imported_by(m):
            a, b = package(m), package(t)
            # a package and one inside it may use each other (a parent's registry, a child's
            # shared types): that is containment, not a circle between peers
            if a != b and not a.startswith(b + ".") and not b.startswith(a + "."):
                edges[a].add(b)
    assert _cycles(packages, edges.__getitem__) == []


def test_the_tarjan_helper_finds_a_circle() -> None:
    succ = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles("abcd", succ.__getitem__) == [["a", "b", "c"]]
    assert _cycles("ab", {"a": {"b"}, "b": set()}.__getitem__) == []


def test_no_module_is_over_500_lines() -> None:
    sizes = {
        str(p.relative_to(ROOT)): len(p.read_text().splitlines())
        for folder in ("fgloc", "factors")
        for p in (ROOT / folder).rglob("*.py")
    }
    assert {p: n for p, n in sizes.items() if n > MAX_LINES} == {}
    assert sizes[str(ENTRY.relative_to(ROOT))] <= MAX_ENTRY_LINES
