"""The layering rule of docs/ARCHITECTURE.md ("Layering"), checked on every module's imports.

world -> agents -> evaluate -> viewer; train uses world, agents and evaluate. Every
``import`` / ``from ... import`` counts, at module level or inside a function, absolute or
relative. The shared top-level modules (io, errors, cliutil and the package's own
``__init__``) may be imported by all and import no package; cli.py may import anything.
"""

from __future__ import annotations

import ast
from pathlib import Path

import ditaeval

PACKAGE_ROOT = Path(ditaeval.__file__).resolve().parent
SHARED = {"ditaeval", "ditaeval.io", "ditaeval.errors", "ditaeval.cliutil", "ditaeval.native_memory",
          "ditaeval.lifetime", "ditaeval.schema"}
LAYERS = ("world", "agents", "evaluate", "train", "viewer", "gym")
# layer -> the layers it may import (besides itself and the shared modules)
ALLOWED = {
    "world": set(),
    "agents": {"world"},
    "evaluate": {"world", "agents"},
    "viewer": {"world", "agents", "evaluate"},
    "train": {"world", "agents", "evaluate"},
    "gym": {"world", "agents", "train"},  # the gymnasium environments: train's reward
    "shared": set(),
}


def module_name(path: Path, root: Path) -> str:
    """``<root>/evaluate/sweep.py`` -> ``ditaeval.evaluate.sweep``; ``__init__.py`` -> its package."""
    parts = ["ditaeval", *path.relative_to(root).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def layer_of(module: str) -> str | None:
    """world / agents / evaluate / train / viewer / gym, "shared", "cli", or None (not ditaeval's)."""
    parts = module.split(".")
    if parts[0] != "ditaeval":
        return None
    if module in SHARED:
        return "shared"
    if module in ("ditaeval.cli", "ditaeval.__main__"):  # __main__: python -m ditaeval
        return "cli"
    return parts[1] if parts[1] in LAYERS else "unknown"


def _from_target(base: str, name: str) -> str:
    """The module ``from base import name`` depends on: ``base``, except that in
    ``from ditaeval import train`` the name is the module (a layer or a shared module)."""
    if base == "ditaeval" and layer_of(f"{base}.{name}") != "unknown":
        return f"{base}.{name}"
    return base


def imported_modules(path: Path, root: Path) -> list[tuple[int, str, str]]:
    """(line, absolute module name, the statement) of every import in the file, wherever it is."""
    module = module_name(path, root).split(".")
    package = module if path.name == "__init__.py" else module[:-1]
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name, ast.unparse(node)) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: level 1 is the module's own package
                anchor = package[:len(package) - (node.level - 1)]
                base = ".".join(anchor + ([node.module] if node.module else []))
            targets = dict.fromkeys(_from_target(base, alias.name) for alias in node.names)  # once each
            found += [(node.lineno, target, ast.unparse(node)) for target in targets]
    return found


def violations(root: Path) -> list[str]:
    """One line per import that breaks the rule: ``file:line: module imports target in `import`; rule``."""
    problems = []
    for path in sorted(root.rglob("*.py")):
        module = module_name(path, root)
        layer = layer_of(module)
        where = f"ditaeval/{path.relative_to(root).as_posix()}"
        if layer == "unknown":
            problems.append(f"{where}: {module} is in no layer; add it to the Layering rule")
            continue
        if layer == "cli":
            continue
        for line, target, statement in imported_modules(path, root):
            target_layer = layer_of(target)
            if target_layer not in (None, "shared", layer) and target_layer not in ALLOWED[layer]:
                allowed = ", ".join(sorted(ALLOWED[layer])) or "no other layer"
                problems.append(f"{where}:{line}: {module} ({layer}) imports {target} ({target_layer}) "
                                f"in `{statement}`; {layer} may import {allowed} and the shared modules")
    return problems


def test_every_module_follows_the_layering_rule():
    problems = violations(PACKAGE_ROOT)
    assert not problems, "layering rule broken (docs/ARCHITECTURE.md, Layering):\n" + "\n".join(problems)


def test_the_check_sees_nested_relative_and_package_imports(tmp_path):
    root = tmp_path / "ditaeval"
    files = {
        "__init__.py": "",
        "io.py": "def f():\n    from ditaeval.world import scene\n",
        "cli.py": "import ditaeval.train.trainer\n",
        "world/__init__.py": "from .. import agents\n",
        "world/scene.py": "from ditaeval.errors import DitaevalError\nfrom . import classes\n",
        "evaluate/__init__.py": "",
        "evaluate/sweep.py": ("import ditaeval\nfrom ditaeval import io, train\n\n\n"
                              "def f():\n    from ..train.judge_training import STOP\n"
                              "    import ditaeval.viewer.app\n    from .runner import run\n"),
        "viewer/app.py": "from ditaeval.evaluate import report\nfrom ditaeval.train import logs\n",
        "extra/thing.py": "",
    }
    for name, text in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)
    found = violations(root)
    assert [line.split(" in `")[0] for line in found] == [
        "ditaeval/evaluate/sweep.py:2: ditaeval.evaluate.sweep (evaluate) imports ditaeval.train (train)",
        "ditaeval/evaluate/sweep.py:6: ditaeval.evaluate.sweep (evaluate) imports ditaeval.train.judge_training "
        "(train)",
        "ditaeval/evaluate/sweep.py:7: ditaeval.evaluate.sweep (evaluate) imports ditaeval.viewer.app (viewer)",
        "ditaeval/extra/thing.py: ditaeval.extra.thing is in no layer; add it to the Layering rule",
        "ditaeval/io.py:2: ditaeval.io (shared) imports ditaeval.world (world)",
        "ditaeval/viewer/app.py:2: ditaeval.viewer.app (viewer) imports ditaeval.train (train)",
        "ditaeval/world/__init__.py:1: ditaeval.world (world) imports ditaeval.agents (agents)",
    ]
    assert found[1].endswith(" in `from ..train.judge_training import STOP`; evaluate may import agents, "
                             "world and the shared modules")
