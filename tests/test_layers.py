"""The package's layering (docs/design.md): every module's imports, function-level ones included, parsed with
``ast``; no import circle, no import from a lower layer to a higher one."""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"

# Low to high: a module may import its own layer's modules and those of lower layers only.
LAYERS = [
    ["qad.errors"], ["qad.paths"], ["qad.schema"], ["qad.distributed"],
    ["qad.data"], ["qad.env"], ["qad.models"], ["qad.export"], ["qad.agent"], ["qad.eval"], ["qad.train"],
    ["qad.viz"], ["qad.pipeline", "qad.additions", "qad.shipped"], ["qad.demo"], ["qad.commands"], ["qad.cli"],
    ["qad.__main__"],
]


def modules() -> dict[str, Path]:
    out = {}
    for path in sorted((SRC / "qad").rglob("*.py")):
        parts = list(path.relative_to(SRC).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def imports(name: str, path: Path, known: set[str]) -> set[str]:
    """The qad modules ``name`` imports anywhere in its file (``from pkg import sub`` counts as ``pkg.sub``)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            subs = [f"{target}.{alias.name}" for alias in node.names if f"{target}.{alias.name}" in known]
            found.update(subs)
            if len(subs) < len(node.names):
                found.add(target)
    return {m for m in found if m in known and m != name}


def graph() -> dict[str, set[str]]:
    mods = modules()
    return {name: imports(name, path, set(mods)) for name, path in mods.items()}


def layer(name: str) -> int | None:
    for rank, prefixes in enumerate(LAYERS):
        if any(name == p or name.startswith(p + ".") for p in prefixes):
            return rank
    return None


def test_every_module_has_a_layer():
    assert [m for m in graph() if m != "qad" and layer(m) is None] == []


def test_no_import_reaches_up():
    upward = sorted(f"{m} -> {d}" for m, deps in graph().items() if m != "qad"
                    for d in deps if d != "qad" and layer(d) > layer(m))
    assert upward == []


def test_no_import_circle():
    """A package's ``__init__`` re-exporting its own submodules is its facade, not a dependency: those edges
    are left out (a submodule may use what its package's ``__init__`` defines)."""
    deps = {m: {d for d in ds if not d.startswith(m + ".")} for m, ds in graph().items()}
    state: dict[str, int] = {}
    circles = []

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(deps[node]):
            if state.get(nxt) == 1:
                circles.append(" -> ".join((stack + [node])[(stack + [node]).index(nxt):] + [nxt]))
            elif nxt not in state:
                visit(nxt, stack + [node])
        state[node] = 2

    for node in sorted(deps):
        if node not in state:
            visit(node, [])
    assert circles == []


def test_models_are_tensors_in_tensors_out():
    """The network reads tensors: the environment and the scan graphs are the agent's (``qad.agent``)."""
    world = sorted(f"{m} -> {d}" for m, deps in graph().items() if m.startswith("qad.models")
                   for d in deps if d.startswith(("qad.env", "qad.data.graph")))
    assert world == []


def test_flags_are_parsed_only_by_the_command_line():
    """``argparse`` lives in ``cli.py`` and ``commands/``: the library takes typed configs."""
    mods = modules()
    parsing = sorted(name for name, path in mods.items()
                     if not (name == "qad.cli" or name.startswith("qad.commands"))
                     and any(isinstance(node, (ast.Import, ast.ImportFrom))
                             and "argparse" in ([a.name for a in node.names] if isinstance(node, ast.Import)
                                                else [node.module or ""])
                             for node in ast.walk(ast.parse(path.read_text()))))
    assert parsing == []


def test_no_function_in_the_package_is_over_80_lines():
    """One screen a function (issue 32); ruff's C901 keeps each at complexity 15 or less (pyproject.toml)."""
    import ast

    long = []
    for path in sorted(SRC.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno - node.lineno + 1 > 80:
                long.append(f"{path.relative_to(SRC)}:{node.lineno} {node.name} ({node.end_lineno - node.lineno + 1})")
    assert not long, long
