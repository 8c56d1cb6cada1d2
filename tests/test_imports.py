"""The layout's rules, checked by parsing every module's imports (issue: no cycles, no reach-ins).

- no import cycle among the project's modules (top-level and function-level imports alike);
- no ``from x import _name`` and no ``x._name`` of another project module;
- imports at module top, except the heavy optional ones (open3d, pycolmap, matplotlib, cv2,
  laspy, pillow_heif, gtsam), which carry a comment saying why they wait;
- no module of ``pipeline/`` or ``cli/`` over ``MAX_MODULE_LINES`` lines.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("fusion_core", "pipeline", "cli")
#: the longest module allowed in pipeline/ and cli/
MAX_MODULE_LINES = 600
#: third-party modules heavy enough to import where they are used (with a comment saying so)
LAZY_OK = {"open3d", "pycolmap", "matplotlib", "cv2", "laspy", "pillow_heif", "gtsam", "PIL"}


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            rel = p.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = p
    return out


MODULES = _modules()


def _resolve(name: str) -> str | None:
    """The project module an imported name refers to (the longest known prefix)."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        cand = ".".join(parts[:n])
        if cand in MODULES:
            return cand
    return None


def _imports(mod: str) -> list[tuple[ast.stmt, str, list[str], bool]]:
    """(node, target module, imported names, at module top) for every project import."""
    tree = ast.parse(MODULES[mod].read_text())
    top = set(map(id, tree.body))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                t = _resolve(a.name)
                if t:
                    out.append((node, t, [], id(node) in top))
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            base = _resolve(node.module)
            if base is None:
                continue
            for a in node.names:
                sub = _resolve(f"{node.module}.{a.name}")
                if sub and sub != base:  # `from pkg import module`
                    out.append((node, sub, [], id(node) in top))
                else:
                    out.append((node, base, [a.name], id(node) in top))
    return out


def _graph() -> dict[str, set[str]]:
    g: dict[str, set[str]] = {m: set() for m in MODULES}
    for m in MODULES:
        for _node, t, _names, _top in _imports(m):
            if t != m and not m.startswith(t + ".") and not (t + ".__init__") == m:
                # a package's __init__ importing its own modules is not a cycle of modules
                if not (MODULES[t].name == "__init__.py" and m.startswith(t + ".")):
                    g[m].add(t)
    return g


def _cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in g[v]:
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

    for v in sorted(g):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles():
    assert _cycles(_graph()) == []


def test_no_private_names_across_modules():
    bad = []
    for m in MODULES:
        for node, t, names, _top in _imports(m):
            if t == m:
                continue
            bad += [f"{m}:{node.lineno} imports {t}.{n}" for n in names if n.startswith("_")]
        src = MODULES[m].read_text()
        tree = ast.parse(src)
        aliases = {}
        for node, t, names, _top in _imports(m):
            if not names and t != m:
                for a in node.names:  # type: ignore[attr-defined]
                    aliases[a.asname or a.name.split(".")[-1]] = t
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and node.attr.startswith("_")
                    and not node.attr.startswith("__") and isinstance(node.value, ast.Name)
                    and node.value.id in aliases):
                bad.append(f"{m}:{node.lineno} uses {aliases[node.value.id]}.{node.attr}")
    assert bad == []


def test_imports_at_module_top():
    bad = []
    for m, path in MODULES.items():
        lines = path.read_text().split("\n")
        tree = ast.parse("\n".join(lines))
        top = set(map(id, tree.body))
        for node in ast.walk(tree):
            if not isinstance(node, ast.Import | ast.ImportFrom) or id(node) in top:
                continue
            if isinstance(node, ast.ImportFrom) and node.level:
                bad.append(f"{m}:{node.lineno} relative import")
                continue
            names = [node.module or ""] if isinstance(node, ast.ImportFrom) else \
                [a.name for a in node.names]
            heavy = all(n.split(".")[0] in LAZY_OK for n in names)
            commented = "#" in lines[node.lineno - 1] or "#" in lines[node.lineno - 2]
            if not (heavy and commented):
                bad.append(f"{m}:{node.lineno} imports {', '.join(names)} inside a function")
    assert bad == []


@pytest.mark.parametrize("pkg", ["pipeline", "cli"])
def test_modules_are_short(pkg):
    long = {str(p.relative_to(ROOT)): n for p in (ROOT / pkg).rglob("*.py")
            if (n := len(p.read_text().split("\n"))) > MAX_MODULE_LINES}
    assert long == {}
