"""The package reads one way (world -> data -> model -> train / evaluate -> envs -> policies): no import cycles.

Every `import` / `from ... import` of a `vidar_world` module, also those inside functions,
is an edge; a cycle between modules fails the test and names its members.
"""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"vidar_world": ROOT / "vidar_world", "vidar_world.envs": ROOT / "envs", "vidar_world.policies": ROOT / "policies"}


def _modules():
    mods = {}
    for pkg, folder in PACKAGES.items():
        for f in folder.rglob("*.py"):
            rel = f.relative_to(folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            name = ".".join([pkg, *parts])
            if name.startswith("vidar_world.envs.") and pkg == "vidar_world" or "csrc" in parts:
                continue
            mods[name] = f
    return mods


def _edges(mods):
    edges = {m: set() for m in mods}
    for m, f in mods.items():
        is_pkg = f.name == "__init__.py"
        base = m if is_pkg else m.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(f.read_text())):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    up = base.split(".")
                    up = up[: len(up) - (node.level - 1)]
                    prefix = ".".join(up + ([node.module] if node.module else []))
                else:
                    prefix = node.module or ""
                targets = [prefix] + [f"{prefix}.{a.name}" for a in node.names]
            for t in targets:
                while t and t not in mods:
                    t = t.rsplit(".", 1)[0] if "." in t else ""
                if t and t != m and not (m.startswith(t + ".") and mods[t].name == "__init__.py"):
                    edges[m].add(t)
    return edges


def _cycles(edges):
    """Tarjan's strongly connected components with more than one module."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges[v]:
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

    for v in edges:
        if v not in index:
            visit(v)
    return out


def test_cycle_finder_finds_a_planted_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycles_between_modules():
    mods = _modules()
    assert "vidar_world.train" in mods and "vidar_world.data.cache" in mods
    edges = _edges(mods)
    assert "vidar_world.data.cache" in edges["vidar_world.data.dataset"]  # the finder sees function-level imports
    # package __init__ files re-export their modules; importing a package is not a cycle with its members
    cycles = _cycles({m: {t for t in e if not (mods[t].name == "__init__.py" and m.startswith(t + "."))}
                      for m, e in edges.items()})
    assert not cycles, f"import cycles: {cycles}"
