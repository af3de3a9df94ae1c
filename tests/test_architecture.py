"""The package's shape: no import cycles (function-level imports count), no private names used across modules,
no long module without a stated reason, and function-level imports only for heavy optional dependencies.

Run alone for a report: ``python tests/test_architecture.py``.
"""

from __future__ import annotations

import ast
import pathlib
import sys
from collections import defaultdict

SRC = pathlib.Path(__file__).resolve().parents[1] / "src" / "durablevs"
MAX_LINES = 600
LONG_REASON = "Why this module is long:"  # a module over MAX_LINES says why in its docstring, after this phrase
# imports that may sit inside a function: heavy or optional third-party dependencies (the CLI answers --help
# without torch; pybullet / matplotlib / vendor SDKs are extras), and the CLI's command modules
LAZY_OK = {"torch", "pybullet", "pybullet_data", "matplotlib", "franky", "franky_sim", "mujoco", "rtde_control",
           "rtde_receive", "xarm", "scipy", "cv2", "numpy"}


def _modules(src: pathlib.Path = SRC) -> dict[str, pathlib.Path]:
    out = {}
    for p in sorted(src.rglob("*.py")):
        parts = p.relative_to(src.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = p
    return out


def _imports(name: str, path: pathlib.Path, mods: dict) -> list[tuple[str, str | None, ast.AST, bool]]:
    """(target module, imported name or None, node, inside a function) for every durablevs import."""
    tree = ast.parse(path.read_text())
    in_func = set()
    for f in ast.walk(tree):
        if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef)):
            in_func.update(id(n) for n in ast.walk(f) if isinstance(n, (ast.Import, ast.ImportFrom)))
    pkg = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for n in ast.walk(tree):
        if isinstance(n, ast.ImportFrom):
            if n.level:
                base = pkg.split(".")[: len(pkg.split(".")) - n.level + 1]
                mod = ".".join(base + ([n.module] if n.module else []))
            else:
                mod = n.module or ""
            for a in n.names:
                if f"{mod}.{a.name}" in mods:
                    out.append((f"{mod}.{a.name}", None, n, id(n) in in_func))
                elif mod in mods:
                    out.append((mod, a.name, n, id(n) in in_func))
        elif isinstance(n, ast.Import):
            out += [(a.name, None, n, id(n) in in_func) for a in n.names if a.name in mods]
    return out


def _graph(mods: dict) -> dict[str, set]:
    g = defaultdict(set)
    for name, path in mods.items():
        for tgt, _, _, _ in _imports(name, path, mods):
            if tgt != name and not name.startswith(tgt + "."):  # a package's own submodule is not an edge back
                g[name].add(tgt)
    return g


def import_cycles(mods: dict | None = None) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan), each a cycle of imports."""
    mods = mods or _modules()
    g = _graph(mods)
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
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

    sys.setrecursionlimit(max(10000, sys.getrecursionlimit()))
    for v in list(mods):
        if v not in index:
            visit(v)
    return out


def private_uses(mods: dict | None = None) -> list[str]:
    """'user -> module._name' for every private name of one module imported or read by another."""
    mods = mods or _modules()
    out = []
    for name, path in mods.items():
        imported_mods = {}
        for tgt, attr, node, _ in _imports(name, path, mods):
            if attr and attr.startswith("_") and not attr.startswith("__") and tgt != name:
                out.append(f"{name} -> {tgt}.{attr}")
            if attr is None:
                for a in node.names:
                    imported_mods[a.asname or a.name.rpartition(".")[2]] = tgt
        if not imported_mods:
            continue
        for n in ast.walk(ast.parse(path.read_text())):
            if (isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name) and n.value.id in imported_mods
                    and n.attr.startswith("_") and not n.attr.startswith("__")):
                out.append(f"{name} -> {imported_mods[n.value.id]}.{n.attr}")
    return sorted(set(out))


def lazy_internal_imports(mods: dict | None = None) -> list[str]:
    """Function-level imports of durablevs modules (allowed only in the CLI, which imports commands on demand)."""
    mods = mods or _modules()
    out = []
    for name, path in mods.items():
        if name.startswith("durablevs.cli"):
            continue
        for tgt, _, node, in_func in _imports(name, path, mods):
            if in_func:
                out.append(f"{name}:{node.lineno} -> {tgt}")
    return out


def lazy_third_party_imports(mods: dict | None = None) -> list[str]:
    """Function-level imports of anything that is neither durablevs nor a heavy optional dependency."""
    mods = mods or _modules()
    out = []
    for name, path in mods.items():
        tree = ast.parse(path.read_text())
        for f in ast.walk(tree):
            if not isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for n in ast.walk(f):
                if isinstance(n, ast.Import):
                    tops = [a.name.split(".")[0] for a in n.names]
                elif isinstance(n, ast.ImportFrom) and not n.level:
                    tops = [(n.module or "").split(".")[0]]
                else:
                    continue
                out += [f"{name}:{n.lineno} -> {t}" for t in tops if t != "durablevs" and t not in LAZY_OK
                        and t not in sys.stdlib_module_names]
    return sorted(set(out))


def long_modules(mods: dict | None = None) -> list[str]:
    mods = mods or _modules()
    out = []
    for name, path in mods.items():
        text = path.read_text()
        lines = text.count("\n")
        doc = ast.get_docstring(ast.parse(text)) or ""
        if lines > MAX_LINES and LONG_REASON not in doc:
            out.append(f"{name}: {lines} lines")
    return out


def test_no_import_cycles():
    assert import_cycles() == []


def test_no_private_names_across_modules():
    assert private_uses() == []


def test_function_level_imports_only_for_heavy_dependencies():
    assert lazy_internal_imports() == []
    assert lazy_third_party_imports() == []


def test_long_modules_say_why():
    assert long_modules() == []


def test_the_checker_sees_a_cycle_and_a_private_import(tmp_path):
    """The checks themselves fail on a package that has what they look for."""
    pkg = tmp_path / "durablevs"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("def f():\n    from durablevs.b import _g\n    return _g\n")
    (pkg / "b.py").write_text("from durablevs import a\n\n\ndef _g():\n    return a.f\n")
    mods = _modules(pkg)
    assert import_cycles(mods) == [["durablevs.a", "durablevs.b"]]
    assert private_uses(mods) == ["durablevs.a -> durablevs.b._g"]
    assert lazy_internal_imports(mods) == ["durablevs.a:2 -> durablevs.b"]


if __name__ == "__main__":
    m = _modules()
    for title, rows in [("import cycles", import_cycles(m)), ("private names across modules", private_uses(m)),
                        ("function-level durablevs imports", lazy_internal_imports(m)),
                        ("function-level light imports", lazy_third_party_imports(m)),
                        ("long modules without a reason", long_modules(m))]:
        print(f"{title}: {len(rows)}")
        for r in rows:
            print("  ", r)
