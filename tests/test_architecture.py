"""The layering rule of docs/ARCHITECTURE.md ("Layering"), checked on every module's imports;
the rule between the families of agents/ ("agents/"); and no circle of imports anywhere.

world -> agents -> evaluate -> viewer; train uses world, agents and evaluate. Every
``import`` / ``from ... import`` counts, at module level or inside a function, absolute or
relative. The shared top-level modules (io, errors, cliutil and the package's own
``__init__``) may be imported by all and import no package; cli.py may import anything.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import networkx as nx
import pytest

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


# -- the families of agents/ and circles -----------------------------------------------------------
FAMILIES = ("mjolnir", "judge", "baselines", "servo")
FAMILY_ALLOWED = {"mjolnir": set(), "judge": {"mjolnir"}, "baselines": {"mjolnir"}, "servo": {"mjolnir", "judge"}}
"""family -> the families it may import (docs/ARCHITECTURE.md, agents/)."""
FAMILY_FREE = ("ditaeval.agents.base", "ditaeval.agents.checkpoints")
"""The modules of agents/ every family builds on: they import no family."""


def family_of(module: str) -> str | None:
    """``ditaeval.agents.judge.agent`` -> ``judge``; None outside the families."""
    parts = module.split(".")
    return parts[2] if len(parts) > 2 and parts[:2] == ["ditaeval", "agents"] and parts[2] in FAMILIES else None


def family_violations(root: Path) -> list[str]:
    """One line per import across the families of agents/ that the rule does not allow."""
    problems = []
    for path in sorted((root / "agents").rglob("*.py")) if (root / "agents").is_dir() else ():
        module = module_name(path, root)
        family = family_of(module)
        for line, target, statement in imported_modules(path, root):
            target_family = family_of(target)
            if target_family is None or target_family == family:
                continue
            if module in FAMILY_FREE or (family is not None and target_family not in FAMILY_ALLOWED[family]):
                where = f"ditaeval/{path.relative_to(root).as_posix()}:{line}"
                problems.append(f"{where}: {module} imports the {target_family} family in `{statement}`")
    return problems


def import_graph(root: Path) -> nx.DiGraph:
    """Module -> the modules of the package it imports (function-level imports included);
    ``from pkg.module import name`` counts as an import of ``pkg.module``."""
    modules = {module_name(path, root): path for path in sorted(root.rglob("*.py"))}
    graph = nx.DiGraph()
    graph.add_nodes_from(modules)
    for module, path in modules.items():
        for _, target, _ in imported_modules(path, root):
            while target not in modules and "." in target:  # an attribute of a module
                target = target.rsplit(".", 1)[0]
            if target in modules and target != module and not module.startswith(f"{target}."):
                graph.add_edge(module, target)
    return graph


def circles(root: Path) -> list[list[str]]:
    """Every set of modules that import one another round in a circle (sorted)."""
    return sorted(sorted(group) for group in nx.strongly_connected_components(import_graph(root)) if len(group) > 1)


def test_the_families_of_agents_follow_their_rule():
    problems = family_violations(PACKAGE_ROOT)
    assert not problems, "agents/ family rule broken (docs/ARCHITECTURE.md, agents/):\n" + "\n".join(problems)


@pytest.mark.slow
def test_no_imports_go_round_in_a_circle():
    found = circles(PACKAGE_ROOT)
    assert not found, "import circles (break each by moving what both need below them):\n" + "\n".join(
        " <-> ".join(group) for group in found)


def test_the_checks_see_a_planted_circle_and_a_family_import(tmp_path):
    root = tmp_path / "ditaeval"
    files = {
        "__init__.py": "",
        "agents/__init__.py": "",
        "agents/base.py": "from ditaeval.agents.judge import agent\n",
        "agents/mjolnir/__init__.py": "",
        "agents/mjolnir/agent.py": "def f():\n    from ..judge.agent import DitaAgent\n",
        "agents/judge/__init__.py": "",
        "agents/judge/agent.py": "from ditaeval.agents.mjolnir.agent import f\n",
        "agents/servo/__init__.py": "",
        "agents/servo/agent.py": ("from ditaeval.agents.judge import agent\n"
                                  "from ditaeval.agents.mjolnir import agent as a\n"),
        "evaluate/__init__.py": "",
        "evaluate/a.py": "import ditaeval.evaluate.b\n",
        "evaluate/b.py": "def f():\n    from ditaeval.evaluate.a import x\n",
        "evaluate/c.py": "from ditaeval.evaluate import a\n",
    }
    for name, text in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)
    assert circles(root) == [["ditaeval.agents.judge.agent", "ditaeval.agents.mjolnir.agent"],
                             ["ditaeval.evaluate.a", "ditaeval.evaluate.b"]]
    assert [line.split(" in `")[0] for line in family_violations(root)] == [
        "ditaeval/agents/base.py:1: ditaeval.agents.base imports the judge family",
        "ditaeval/agents/mjolnir/agent.py:2: ditaeval.agents.mjolnir.agent imports the judge family",
    ]


# -- the Layering table of docs/ARCHITECTURE.md against the code ------------------------------------
ARCHITECTURE = PACKAGE_ROOT.parent / "docs" / "ARCHITECTURE.md"


def layering_table(text: str) -> dict[str, tuple[set[str], set[str]]]:
    """layer -> (the layers its row allows, the modules it names in brackets, e.g.
    ``evaluate.rollout``) from the Layering table."""
    section = text.split("## Layering", 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in section.splitlines():
        found = re.match(r"\| `(\w+)/` \| (.*) \|$", line)
        if found:
            names = re.findall(r"`([\w.]+)`", found.group(2))
            rows[found.group(1)] = ({n for n in names if n in LAYERS}, {n for n in names if "." in n})
    return rows


def imported_from_layers(root: Path, layer: str) -> set[str]:
    """``other_layer.module`` for every module of another layer that ``layer``'s modules import."""
    found = set()
    for path in sorted((root / layer).rglob("*.py")):
        for _, target, _ in imported_modules(path, root):
            parts = target.split(".")
            if layer_of(target) in LAYERS and parts[1] != layer and len(parts) > 2:
                found.add(".".join(parts[1:3]))
    return found


@pytest.mark.slow
def test_the_layering_table_says_what_the_code_imports():
    table = layering_table(ARCHITECTURE.read_text(encoding="utf-8"))
    assert set(table) == set(LAYERS), sorted(table)
    for layer, (allowed, named) in table.items():
        assert allowed == ALLOWED[layer], (layer, allowed)
        imported = imported_from_layers(PACKAGE_ROOT, layer)
        for other in {name.split(".")[0] for name in named}:
            listed = {name for name in named if name.startswith(f"{other}.")}
            used = {name for name in imported if name.startswith(f"{other}.")}
            assert listed == used, (f"the {layer}/ row of the Layering table names {sorted(listed)}, "
                                    f"the code imports {sorted(used)}")
