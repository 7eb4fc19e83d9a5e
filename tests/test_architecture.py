"""docs/architecture.md's rules against the code: a module imports only from its own layer and
the layers above it, and every module is in the table; JAX's internals only where no public API
exists; each module declares `__all__`, and no file takes another module's private names."""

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


# --- each module's public names (`__all__`) and who may use what ------------------------------

def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in PACKAGE.rglob("*.py") if p.name != "__main__.py"}


def declared(tree: ast.Module) -> set[str] | None:
    """A module's `__all__`: a literal list, or `sorted(<dict literal's name>)` (the package's
    lazily loaded exports); None when it has none."""
    assigned = {t.id: node.value for node in tree.body if isinstance(node, ast.Assign)
                for t in node.targets if isinstance(t, ast.Name)}
    value = assigned.get("__all__")
    if isinstance(value, ast.Call) and getattr(value.func, "id", None) == "sorted":
        return {k.value for k in assigned[value.args[0].id].keys}
    return None if value is None else set(ast.literal_eval(value))


def top_level(tree: ast.Module) -> tuple[set[str], set[str]]:
    """(every name a module binds at its top level, the functions and classes among them)."""
    bound, defined = set(), set()
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            bound.add(node.name)
            defined.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            bound.update(n.id for t in targets for n in ast.walk(t) if isinstance(n, ast.Name))
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            bound.update((a.asname or a.name).split(".")[0] for a in node.names)
    return bound, defined


PUBLIC = {name: declared(ast.parse(path.read_text())) for name, path in MODULES.items()}


def test_every_module_declares_its_public_names():
    """`__all__` in every module: it names only what the module binds, and every function or
    class without a leading underscore is in it (a helper used only at home is private)."""
    wrong = []
    for name, path in MODULES.items():
        tree = ast.parse(path.read_text())
        public = PUBLIC[name]
        if public is None:
            wrong.append(f"{name}: no __all__")
            continue
        bound, defined = top_level(tree)
        if "__getattr__" not in bound:  # a lazily loading package binds its names on first use
            wrong += [f"{name}.__all__ names {n}, which it does not bind" for n in public - bound]
        wrong += [f"{name}.{n} is public but not in __all__" for n in sorted(defined)
                  if not n.startswith("_") and n not in public]
    assert wrong == []


def taken(path: Path) -> list[tuple[str, str, int]]:
    """(module, name, line) for each name a file takes from a module of the package: by
    `from jaxnmpc.<module> import name` or as `alias.name` of an imported module."""
    tree = ast.parse(path.read_text())
    alias, out = {}, []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "jaxnmpc":
                    alias[a.asname or "jaxnmpc"] = a.name if a.asname else "jaxnmpc"
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module and (
                node.module.split(".")[0] == "jaxnmpc"):
            for a in node.names:
                if f"{node.module}.{a.name}" in MODULES:
                    alias[a.asname or a.name] = f"{node.module}.{a.name}"
                else:
                    out.append((node.module, a.name, node.lineno))
    out += [(alias[node.value.id], node.attr, node.lineno) for node in ast.walk(tree)
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
            and node.value.id in alias and f"{alias[node.value.id]}.{node.attr}" not in MODULES]
    return out


def test_no_file_takes_another_modules_private_or_unlisted_names():
    """docs/architecture.md's rule: a leading underscore is used only at home (the package,
    the benchmarks, the experiments, the examples and the tests), and outside the tests only
    the names in a module's `__all__` are taken from it."""
    wrong = []
    for folder in ("jaxnmpc", "benchmarks", "experiments", "examples", "tests"):
        for path in (ROOT / folder).rglob("*.py"):
            home = module_name(path)
            for module, name, line in taken(path):
                if module == home or module not in MODULES:
                    continue
                where = f"{path.relative_to(ROOT)}:{line} takes {module}.{name}"
                if name.startswith("_") and not name.startswith("__"):
                    wrong.append(f"{where}: private")
                elif folder != "tests" and name not in PUBLIC[module]:
                    wrong.append(f"{where}: not in its __all__")
    assert wrong == []


# the fields of geometry.Obstacles' layout (and the names a restatement of it would take)
OBSTACLE_LAYOUT = {"spheres", "sphere_mask", "boxes", "box_mask", "sphere_centers",
                   "sphere_radius", "box_center", "box_half", "box_rotation"}
# classes whose `spheres` is something else: predictor states, measured or true positions
NOT_A_LAYOUT = {"ControllerState", "Measurements", "Foresight", "Trace"}


def test_the_obstacle_layout_is_declared_once():
    """docs/architecture.md's recipe for a new obstacle kind rests on it: only
    `geometry.Obstacles` declares obstacle slots and masks; a scene, the controller's world
    and the CasADi mirror's problem hold an Obstacles."""
    owners = []
    for name, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef) and node.name not in NOT_A_LAYOUT:
                fields = {s.target.id for s in node.body
                          if isinstance(s, ast.AnnAssign) and isinstance(s.target, ast.Name)}
                if fields & OBSTACLE_LAYOUT:
                    owners.append(f"{name}.{node.name}")
    assert owners == ["jaxnmpc.geometry.Obstacles"]


def test_the_recipes_name_what_exists():
    """Every `module.name` (and `module.Class.attribute`) that docs/architecture.md's
    "Changing things" gives, with module a module of the package, exists."""
    import importlib

    text = (ROOT / "docs" / "architecture.md").read_text()
    recipes = text[text.index("## Changing things"):]
    short = {n.rsplit(".", 1)[-1]: n for n in MODULES}
    # a class named alone (`Obstacles.moved`): the module whose __all__ has it
    owner = {c: m for m, names in PUBLIC.items() for c in names or () if c[:1].isupper()}
    missing, seen = [], 0
    for ref in set(re.findall(r"`([A-Za-z_]\w*(?:\.[A-Za-z_]\w*)+)`", recipes)):
        head, *rest = ref.split(".")
        if rest == ["py"] or (head not in short and head not in owner):  # a file, or not ours
            continue
        seen += 1
        if head in short:
            obj = importlib.import_module(short[head])
        else:
            obj, rest = importlib.import_module(owner[head]), [head, *rest]
        for part in rest:
            if not hasattr(obj, part):
                missing.append(ref)
                break
            obj = getattr(obj, part)
    assert seen >= 10 and missing == []
