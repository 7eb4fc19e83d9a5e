"""docs/architecture.md's layer table against the package's imports: a module imports only from
its own layer and the layers above it, and every module is in the table."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "jaxnmpc"


def layers() -> dict[str, int]:
    """Top-level module or package name -> its layer's row in the table (0 at the top)."""
    text = (ROOT / "docs" / "architecture.md").read_text()
    table = text[text.index("| layer | modules |"):].split("\n\n")[0].splitlines()[2:]
    rank = {}
    for i, row in enumerate(table):
        modules = row.split("|")[2]
        for name in re.findall(r"`([\w/]+)", modules):
            rank.setdefault(name.split("/")[0], i)
    return rank


def imported(path: Path) -> set[str]:
    """The package's top-level modules that a file imports."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            parts = node.module.split(".")
            if parts[0] == "jaxnmpc":
                names.update([parts[1]] if len(parts) > 1 else [a.name for a in node.names])
        elif isinstance(node, ast.Import):
            names.update(a.name.split(".")[1] for a in node.names
                         if a.name.startswith("jaxnmpc."))
    return names


def test_every_module_is_in_the_layer_table():
    rank = layers()
    tops = {p.stem if p.is_file() else p.name for p in PACKAGE.iterdir()
            if (p.suffix == ".py" and p.stem != "__init__") or (p / "__init__.py").exists()}
    assert tops - set(rank) == set(), "modules missing from docs/architecture.md"


def test_no_module_imports_from_a_layer_below_its_own():
    rank = layers()
    wrong = []
    for path in PACKAGE.rglob("*.py"):
        top = path.relative_to(PACKAGE).parts[0].removesuffix(".py")
        if top == "__init__":
            continue
        for name in imported(path):
            if name in rank and name != top and rank[name] > rank[top]:
                wrong.append(f"{path.relative_to(ROOT)} imports {name}")
    assert wrong == []


# JAX's internals that have no public handle: whether the backend has started (joining a run
# must come first) and the distributed runtime's client (its heartbeat settings)
JAX_INTERNALS = {"jaxnmpc/distributed.py": {"jax._src.xla_bridge", "jax._src.distributed"}}


def modules_imported(path: Path) -> set[str]:
    """Every module a file imports, by its full name (`from a import b`: a.b as well as a)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


def test_no_module_reaches_into_jax_internals_where_a_public_api_exists():
    """`jax._src` only where docs/architecture.md's rule allows it (JAX_INTERNALS), in the
    package, the benchmarks, the experiments and the examples."""
    wrong = []
    for folder in ("jaxnmpc", "benchmarks", "experiments", "examples"):
        for path in (ROOT / folder).rglob("*.py"):
            name = str(path.relative_to(ROOT))
            allowed = JAX_INTERNALS.get(name, set())
            wrong += [f"{name} imports {m}" for m in sorted(modules_imported(path))
                      if m.startswith("jax._src.")
                      and not any(m == a or m.startswith(f"{a}.") for a in allowed)]
    assert wrong == []
