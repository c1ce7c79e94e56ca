"""The shape of the code, read with `ast`: short functions, no private names across modules, no
import cycle, and the layers datagen <- train <- plan (nothing points up)."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("datagen", "train", "plan")
MAX_FUNCTION_LINES = 80
# Builders of argparse parsers: one add_argument per flag, long by nature.
PARSER_BUILDERS = {"_parser", "_split_and_recipe_flags"}
# What each package may import of the others.
ALLOWED_LAYERS = {"datagen": {"datagen"}, "train": {"datagen", "train"},
                  "plan": {"datagen", "train", "plan"}}


def _modules() -> dict[str, Path]:
    """Dotted module name -> file, for every module of the three packages."""
    found = {}
    for package in PACKAGES:
        for path in sorted((REPO / package).rglob("*.py")):
            parts = path.relative_to(REPO).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            found[name] = path
    return found


MODULES = _modules()
TREES = {name: ast.parse(path.read_text(), str(path)) for name, path in MODULES.items()}


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST):
    """Every import statement run at some point (module level or inside a function), skipping
    `if TYPE_CHECKING:` blocks, which never run."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and _is_type_checking(node):
            stack.extend(node.orelse)
            continue
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        stack.extend(ast.iter_child_nodes(node))


def _resolve(module: str, node: ast.ImportFrom) -> str:
    """The absolute module an ImportFrom names (relative imports resolved against `module`)."""
    if not node.level:
        return node.module or ""
    is_package = MODULES[module].name == "__init__.py"
    base = module.split(".")
    base = base if is_package else base[:-1]
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _edges() -> dict[str, set[str]]:
    """module -> the project modules it imports (a `from package import module` counts as
    importing that module)."""
    edges: dict[str, set[str]] = {name: set() for name in MODULES}
    for name, tree in TREES.items():
        for node in _imports(tree):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            else:
                source = _resolve(name, node)
                targets = [source]
                targets += [f"{source}.{alias.name}" for alias in node.names
                            if f"{source}.{alias.name}" in MODULES]
            for target in targets:
                while target and target not in MODULES:
                    target = target.rpartition(".")[0]
                if target and target != name:
                    edges[name].add(target)
    return edges


def _function_lengths():
    for name, tree in TREES.items():
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                yield name, node.name, node.end_lineno - node.lineno + 1


def test_no_function_outside_the_parser_builders_is_over_80_lines():
    long = [f"{module}.{function}: {lines} lines" for module, function, lines in _function_lengths()
            if lines > MAX_FUNCTION_LINES and function not in PARSER_BUILDERS]
    assert not long, long


def test_no_module_imports_another_modules_private_name():
    private = []
    for name, tree in TREES.items():
        for node in _imports(tree):
            if not isinstance(node, ast.ImportFrom):
                continue
            source = _resolve(name, node)
            if source.split(".")[0] not in PACKAGES or source == name:
                continue
            private += [f"{name} imports {source}.{alias.name}" for alias in node.names
                        if alias.name.startswith("_") and not alias.name.endswith("__")]
    assert not private, sorted(set(private))


def test_no_import_cycle():
    edges = _edges()
    cycles, state = [], {}

    def visit(node: str, path: list[str]) -> None:
        state[node] = "open"
        for target in sorted(edges[node]):
            if state.get(target) == "open":
                cycles.append(" -> ".join(path[path.index(target):] + [target]))
            elif target not in state:
                visit(target, path + [target])
        state[node] = "done"

    for module in sorted(MODULES):
        if module not in state:
            visit(module, [module])
    assert not cycles, cycles


def test_layers_datagen_then_train_then_plan():
    upward = [f"{name} imports {target}" for name, targets in _edges().items()
              for target in targets
              if target.split(".")[0] not in ALLOWED_LAYERS[name.split(".")[0]]]
    assert not upward, upward


def test_the_checks_see_the_code():
    """The scan finds the modules and edges it is meant to judge (a guard against a test that
    passes because it reads nothing)."""
    edges = _edges()
    assert {"datagen.config", "train.fit", "plan.cli"} <= set(MODULES)
    assert "datagen.config" in edges["train.config"] and "train.checkpoint" in edges["plan.model"]
    assert "datagen.shards" in edges["datagen.export"]  # a relative import, resolved
