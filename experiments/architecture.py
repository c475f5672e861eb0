"""The layers of jaxmesh and the imports between its modules: a figure, a module table and a check.

Usage::

    python experiments/architecture.py [--out results/architecture]

Parses every module of ``jaxmesh/`` (imports inside functions count), assigns each to its layer
(:data:`LAYERS`, bottom first), and writes ``layers.png`` (the modules by layer, an arrow per
import between layers) and ``modules.md`` (a line per module: layer, lines, what it holds, taken
from its docstring). It exits with status 1 if an import goes up a layer or a module has no layer;
``tests/test_architecture.py`` runs the same checks, with those of the house rules: no import cycle, no
``_``-prefixed name of one module used in another, no module over 600 lines.
"""

from __future__ import annotations

import argparse
import ast
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "jaxmesh"

#: No module is longer than this (lines).
MAX_LINES = 600

#: Layers, bottom first: (name, module prefixes). A module may import from its own layer and the ones below.
LAYERS = (
    ("geometry", ("geometry", "mesh", "templates", "version", "cache")),
    ("forces, image, operators, files, data", ("forces", "image", "operators", "transforms", "io", "viz", "metrics",
                                               "data", "phantoms")),
    ("dynamics", ("integrators", "stability", "simulate", "actuation", "pose")),
    ("shape, meshing, equilibrium", ("shape", "meshing", "equilibrium")),
    ("fitting", ("fitting",)),
    ("volume, measures", ("volume", "morphometry")),
    ("commands", ("cli", "bench", "cohort", "studio", "__main__")),
)


def modules() -> dict[str, Path]:
    """``{dotted name relative to jaxmesh: path}`` of every module (a package by its ``__init__``)."""
    out = {}
    for p in sorted(PKG.rglob("*.py")):
        rel = p.relative_to(PKG).with_suffix("")
        parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
        out[".".join(parts) or "__init__"] = p
    return out


def layer_of(name: str) -> int | None:
    """Index of the layer of module ``name`` (``"fitting.common"``), or None."""
    head = name.split(".")[0]
    for k, (_, prefixes) in enumerate(LAYERS):
        if head in prefixes:
            return k
    return None


def _resolve(mod: str, is_pkg: bool, level: int, target: str | None) -> str:
    if level == 0:
        return (target or "")[len("jaxmesh."):] if (target or "").startswith("jaxmesh.") else (
            "__init__" if target == "jaxmesh" else "")
    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
    base = base[: len(base) - (level - 1)] if level > 1 else base
    return ".".join([b for b in base if b] + ([target] if target else []))


def imports(mods: dict[str, Path]) -> dict[str, set[str]]:
    """``{module: {modules it imports}}`` among jaxmesh's modules (package re-exports resolved to packages)."""
    edges: dict[str, set[str]] = {m: set() for m in mods}
    for m, p in mods.items():
        is_pkg = p.name == "__init__.py"
        for node in ast.walk(ast.parse(p.read_text())):
            targets = []
            if isinstance(node, ast.ImportFrom):
                base = _resolve(m, is_pkg, node.level, node.module)
                if node.level == 0 and not (node.module or "").startswith("jaxmesh"):
                    continue
                for a in node.names:
                    sub = f"{base}.{a.name}" if base and base != "__init__" else a.name
                    targets.append(sub if sub in mods else base)
            elif isinstance(node, ast.Import):
                targets = [_resolve(m, is_pkg, 0, a.name) for a in node.names if a.name.startswith("jaxmesh")]
            for t in targets:
                if t in mods and t != m:
                    edges[m].add(t)
    return edges


def violations(mods, edges) -> list[str]:
    """Imports that go up a layer, and modules without a layer (package ``__init__`` files re-export: exempt)."""
    bad = []
    for m in mods:
        if m == "__init__":
            continue
        if layer_of(m) is None:
            bad.append(f"{m}: no layer (add it to LAYERS in experiments/architecture.py)")
            continue
        if mods[m].name == "__init__.py":
            continue
        for t in sorted(edges[m]):
            lt = layer_of(t) if t != "__init__" else len(LAYERS) - 1  # the public API: for the commands only
            if lt is not None and lt > layer_of(m):
                bad.append(f"{m} (layer {LAYERS[layer_of(m)][0]!r}) imports {t} from a layer above")
    return bad


def private_uses(mods) -> list[str]:
    """``_``-prefixed names one module imports from, or reads off, another jaxmesh module."""
    bad = []
    for m, p in mods.items():
        is_pkg = p.name == "__init__.py"
        tree = ast.parse(p.read_text())
        bound = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.level or (node.module or "").startswith("jaxmesh")):
                base = _resolve(m, is_pkg, node.level, node.module)
                for a in node.names:
                    sub = f"{base}.{a.name}" if base and base != "__init__" else a.name
                    if sub in mods:
                        bound[a.asname or a.name] = sub
                    elif a.name.startswith("_") and not a.name.startswith("__") and base != m:
                        bad.append(f"{m} imports {a.name} from {base}")
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in bound
                    and node.attr.startswith("_") and not node.attr.startswith("__") and bound[node.value.id] != m):
                bad.append(f"{m} uses {node.value.id}.{node.attr}")
    return bad


def cycles(mods, edges) -> list[list[str]]:
    """Import cycles among the modules (package ``__init__`` re-exports excluded), by depth-first search."""
    nodes = [m for m in mods if mods[m].name != "__init__.py"]
    graph = {m: [t for t in edges[m] if t in nodes] for m in nodes}
    state, found, stack = {}, [], []

    def visit(v):
        state[v] = 1
        stack.append(v)
        for w in graph[v]:
            if state.get(w) == 1:
                found.append(stack[stack.index(w):] + [w])
            elif w not in state:
                visit(w)
        stack.pop()
        state[v] = 2

    for v in nodes:
        if v not in state:
            visit(v)
    return found


def _summary(path: Path) -> str:
    doc = ast.get_docstring(ast.parse(path.read_text())) or ""
    first = doc.strip().split("\n\n")[0].replace("\n", " ")
    first = re.sub(r":(?:func|meth|mod|class|data|attr):`~?([^`]+)`", r"`\1`", first).replace("``", "`")
    return first.replace("|", "\\|")


def module_table(mods) -> str:
    """The markdown of ``modules.md``: a line per module, top layer first."""
    rows = ["| layer | module | what it holds |", "|---|---|---|"]
    for k in reversed(range(len(LAYERS))):
        for m in sorted(n for n in mods if layer_of(n) == k):
            rows.append(f"| {LAYERS[k][0]} | `{m.replace('.', '/')}{'/' if mods[m].name == '__init__.py' else '.py'}` "
                        f"| {_summary(mods[m])} |")
    return "# jaxmesh modules by layer\n\nMade by `python experiments/architecture.py`.\n\n" + "\n".join(rows) + "\n"


def draw(mods, edges, out: Path):
    """Packages drawn as one box listing their modules; one arrow per pair of boxes, its width the import count."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    heads = sorted({m.split(".")[0] for m in mods if m != "__init__"})
    subs = {h: sorted(m.split(".", 1)[1] for m in mods if m.startswith(h + ".")) for h in heads}
    count: dict = {}
    for m, ts in edges.items():
        for t in ts:
            a, b = m.split(".")[0], t.split(".")[0]
            if a != b and "__init__" not in (a, b) and layer_of(a) != layer_of(b):
                count[(a, b)] = count.get((a, b), 0) + 1
    pos = {}
    fig, ax = plt.subplots(figsize=(14, 9.5))
    for k, (name, _) in enumerate(LAYERS):
        row = [h for h in heads if layer_of(h) == k]
        for i, h in enumerate(row):
            x = (i + 0.5) / max(len(row), 1)
            pos[h] = (x, k)
            label = f"{h}/" + ("\n" + "\n".join(subs[h]) if subs[h] else "") if subs[h] else f"{h}.py"
            ax.text(x, k, label, ha="center", va="center", fontsize=7.5 if not subs[h] else 6.5,
                    bbox=dict(boxstyle="round,pad=0.3", fc="#fdf3e1" if subs[h] else "#eef3fb",
                              ec="#aa7733" if subs[h] else "#5577aa", lw=0.7), zorder=3)
        ax.text(-0.02, k, name, ha="right", va="center", fontsize=9, weight="bold")
    for (a, b), n in count.items():
        (x0, y0), (x1, y1) = pos[a], pos[b]
        ax.annotate("", xy=(x1, y1 + 0.12), xytext=(x0, y0 - 0.12), zorder=1,
                    arrowprops=dict(arrowstyle="->", lw=0.4 + 0.35 * n, color="#6b7f99", alpha=0.45))
    ax.set_xlim(-0.3, 1.02)
    ax.set_ylim(-0.7, len(LAYERS) - 0.3)
    ax.axis("off")
    ax.set_title("jaxmesh: modules by layer, bottom up; every import points down a layer (arrow width: imports)\n"
                 "data flow: volume -> plane -> slice -> image field -> forces -> scan or gradient fit -> mesh -> mask "
                 "-> measures", fontsize=10)
    fig.savefig(out / "layers.png", dpi=110, bbox_inches="tight")
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "results" / "architecture"))
    ap.add_argument("--check", action="store_true", help="only check the layering (no files)")
    args = ap.parse_args(argv)
    mods = modules()
    edges = imports(mods)
    bad = violations(mods, edges) + private_uses(mods) + [" -> ".join(c) for c in cycles(mods, edges)]
    bad += [f"{m}: {p.read_text().count(chr(10))} lines (at most {MAX_LINES})" for m, p in mods.items()
            if p.read_text().count("\n") > MAX_LINES]
    for line in bad:
        print("house rule:", line)
    if not args.check:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "modules.md").write_text(module_table(mods))
        draw(mods, edges, out)
        (out / "imports.json").write_text(json.dumps({m: sorted(t) for m, t in edges.items()}, indent=1) + "\n")
        print(f"wrote {out / 'layers.png'}, {out / 'modules.md'}, {out / 'imports.json'}")
    print(f"{len(mods)} modules, {sum(map(len, edges.values()))} imports, {len(bad)} findings (layering, private "
          "names, cycles, length)")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
