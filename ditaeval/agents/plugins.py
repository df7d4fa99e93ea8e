"""Agents from outside ditaeval: ``--agent package.module:factory`` or an installed entry point.

An agent name that is not one of ``registry.AGENT_NAMES`` is a plug-in spec:

- ``package.module:factory`` (``factory`` may be a dotted attribute path): the module is
  imported as ``python -m`` would import it, with the working folder on ``sys.path``;
- ``NAME`` without a colon: the entry point ``NAME`` of the group ``ditaeval.agents``
  (``importlib.metadata.entry_points``), whose value is such a ``module:factory``; a package
  declares it under ``[project.entry-points."ditaeval.agents"]`` in its pyproject.toml.

The factory is called with keywords, as every shipped agent is built (docs/PLUGINS.md)::

    factory(num_slots=B, checkpoints={"policy": Path, ...}, threshold=1.5, device="cpu",
            options={"key": "value", ...}) -> Agent

and must return an object of the batched ``Agent`` protocol (``agents/base.py``): a string
``name`` (the records' ``agent``), ``reset(slots, episodes, scenes)`` and ``act(slots,
states, uniforms) -> StepResult``. ``CheckedAgent`` wraps it: every ``StepResult`` is
checked (``check_step``) and anything the plug-in raises becomes one ``PluginError`` line
naming the spec, what failed and where. Torch-free: nothing heavy is imported here.
"""

from __future__ import annotations

import importlib
import os
import re
import sys
import traceback
from collections.abc import Callable
from importlib import metadata
from pathlib import Path

import numpy as np

from ditaeval.agents.base import DECISION_INDEX, DECISIONS, StepResult
from ditaeval.errors import DitaevalError
from ditaeval.world.scene import NUM_ACTIONS

AGENT_GROUP = "ditaeval.agents"
PROTOCOL = "docs/PLUGINS.md"
AGENT_ATTRIBUTES = ("name", "reset", "act")
# Decisions of eq. 2 that read p_d (and p_lambda), and those that sample P_con or P_sub.
NEEDS_P_D = tuple(DECISION_INDEX[name] for name in ("fused", "judge_stop", "judge_go"))
NEEDS_P_LAMBDA = (*NEEDS_P_D, DECISION_INDEX["undetected"])


class PluginError(DitaevalError):
    """A plug-in that broke its protocol (the runner then keeps no file of this run)."""


# -- finding a plug-in ----------------------------------------------------------------------------
def is_spec(name: str) -> bool:
    """Whether ``name`` names a plug-in by ``module:factory`` (else: a shipped or installed name)."""
    return ":" in name


def installed_names(group: str = AGENT_GROUP) -> list[str]:
    """The entry-point names installed in ``group``, sorted."""
    return sorted({entry.name for entry in metadata.entry_points(group=group)})


def target_of(spec: str, group: str = AGENT_GROUP, flag: str = "--agent",
              known: tuple[str, ...] = ()) -> str:
    """``module:attribute`` of a plug-in spec: the spec itself, or its entry point's value.

    ``known``: the shipped names, listed in the error for a name that is neither."""
    if is_spec(spec):
        module, _, attribute = spec.partition(":")
        if not module or not attribute or ":" in attribute:
            raise PluginError(f"{flag} {spec!r}: a plug-in is package.module:factory (one colon)")
        return spec
    entries = [entry for entry in metadata.entry_points(group=group) if entry.name == spec]
    values = sorted({entry.value for entry in entries})
    if not values:
        installed = ", ".join(installed_names(group)) or "none is installed"
        if flag == "--agent":
            raise PluginError(f"unknown agent {spec!r}: use one of {', '.join(known) or 'the shipped names'}, "
                              f"a plug-in package.module:factory, or an installed {group} entry point ({installed})")
        raise PluginError(f"{flag} {spec!r}: no module:factory and no installed {group} entry point of that "
                          f"name ({installed})")
    if len(values) > 1:
        raise PluginError(f"{flag} {spec!r}: the {group} entry point is installed {len(values)} times "
                          f"({', '.join(values)}); give the one meant as package.module:factory")
    return target_of(values[0], group, flag)


def _working_folder_on_path() -> None:
    """Put the working folder on ``sys.path`` as ``python -m`` does (the console script does
    not), so ``--agent mymodule:factory`` finds ``./mymodule.py``. Spawned workers inherit it."""
    here = os.getcwd()
    if here not in sys.path and "" not in sys.path:
        sys.path.insert(0, here)


def load_object(spec: str, group: str = AGENT_GROUP, flag: str = "--agent",
                known: tuple[str, ...] = ()) -> Callable:
    """The callable a plug-in spec names (imported; a one-line ``PluginError`` otherwise)."""
    target = target_of(spec, group, flag, known)
    module_name, _, attribute = target.partition(":")
    _working_folder_on_path()
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        if err.name and (module_name == err.name or module_name.startswith(err.name + ".")):
            raise PluginError(f"{flag} {spec}: no module named {err.name!r} (run from the folder that "
                              f"holds it, or install its package)") from None
        raise PluginError(f"{flag} {spec}: importing {module_name} failed: {one_line(err)}") from None
    except Exception as err:  # the plug-in's own import-time code
        raise PluginError(f"{flag} {spec}: importing {module_name} raised {one_line(err)}{raised_where(err)}") from None
    found = module
    for part in attribute.split("."):
        if not hasattr(found, part):
            raise PluginError(f"{flag} {spec}: module {module_name} has no attribute {attribute!r}")
        found = getattr(found, part)
    if not callable(found):
        raise PluginError(f"{flag} {spec}: {attribute} is a {type(found).__name__}, not a callable factory")
    return found


def describe(spec: str, group: str = AGENT_GROUP) -> dict:
    """What a run's manifest records of a plug-in: the spec, its ``module:factory`` and the
    module's file with its sha256 (provenance only: a changed file does not block ``--resume``)."""
    from ditaeval.io import portable_path, sha256_file

    target = target_of(spec, group)
    module = sys.modules.get(target.partition(":")[0])
    path = getattr(module, "__file__", None)
    return {"spec": spec, "target": target,
            "module_file": portable_path(path) if path else None,
            "module_sha256": sha256_file(Path(path)) if path else None}


# -- the run's settings for a plug-in ------------------------------------------------------------
DEVICE = re.compile(r"cpu|cuda(:\d+)?|mps")
OPTION_KEY = re.compile(r"[A-Za-z_][\w.-]*")


def parse_options(pairs: list[str] | None, flag: str = "--agent-option") -> dict[str, str]:
    """``["KEY=VALUE", ...]`` -> ``{KEY: VALUE}`` in the order given (keys unique; a value is text)."""
    options: dict[str, str] = {}
    for pair in pairs or []:
        key, equals, value = pair.partition("=")
        if not equals or not OPTION_KEY.fullmatch(key):
            raise DitaevalError(f"{flag} {pair!r}: give KEY=VALUE (KEY: letters, digits, _ . -)")
        if key in options:
            raise DitaevalError(f"{flag} {key} is given twice")
        options[key] = value
    return options


def check_device(device: str) -> str:
    """``device`` if it names a torch device a plug-in may use: cpu, cuda, cuda:N or mps."""
    if not DEVICE.fullmatch(device):
        raise DitaevalError(f"--device {device!r}: use cpu, cuda, cuda:N or mps")
    return device


# -- building and checking an agent ---------------------------------------------------------------
def make_plugin_agent(spec: str, num_slots: int, checkpoints: dict[str, Path], threshold: float,
                      device: str = "cpu", options: dict[str, str] | None = None,
                      known: tuple[str, ...] = ()) -> CheckedAgent:
    """The plug-in agent ``spec`` for ``num_slots`` slots, checked and wrapped (``CheckedAgent``)."""
    factory = load_object(spec, known=known)
    try:
        agent = factory(num_slots=num_slots, checkpoints=dict(checkpoints), threshold=float(threshold),
                        device=device, options=dict(options or {}))
    except DitaevalError as err:  # already one line, e.g. a shipped agent's missing checkpoint
        raise PluginError(f"agent {spec}: {err}") from None
    except Exception as err:
        raise PluginError(f"agent {spec}: the factory raised {one_line(err)}{raised_where(err)}") from None
    check_agent(agent, spec)
    return CheckedAgent(agent, spec)


def check_agent(agent: object, spec: str) -> None:
    """Refuse, in one line, an object that is not a batched ``Agent``: what it lacks."""
    missing = [attribute for attribute in AGENT_ATTRIBUTES if not hasattr(agent, attribute)]
    if missing:
        raise PluginError(f"agent {spec}: the factory returned {kind_of(agent)} without "
                          f"{' and '.join(missing)}; an agent has a name, reset(slots, episodes, scenes) "
                          f"and act(slots, states, uniforms) ({PROTOCOL})")
    if not isinstance(agent.name, str) or not agent.name:
        raise PluginError(f"agent {spec}: its name is {agent.name!r}, not a non-empty string (the "
                          f"records' 'agent')")
    for method in ("reset", "act"):
        if not callable(getattr(agent, method)):
            raise PluginError(f"agent {spec}: its {method} is {kind_of(getattr(agent, method))}, not a method")


def check_step(result: object, batch: int, spec: str) -> StepResult:
    """``result`` if it is a valid ``StepResult`` for ``batch`` rows, else one ``PluginError``
    line naming the field and the first bad row.

    Each field a numpy array of shape [batch]; ``action`` integers in 0..5, ``decision``
    integers indexing ``DECISIONS``, ``policy_action`` integers in -1..5, ``p_lambda`` and
    ``p_d`` floats in [0, 1] or NaN (absent). A decision that eq. 2 makes from p_d (fused,
    judge_stop, judge_go) needs p_d and p_lambda, ``undetected`` needs p_lambda; and a row
    without p_lambda beside rows with one is a policy that gave NaN."""
    where = f"agent {spec}: act"
    if not isinstance(result, StepResult):
        raise PluginError(f"{where} returned {kind_of(result)}, not a ditaeval.agents.base.StepResult")
    for field, low, high in (("action", 0, NUM_ACTIONS - 1), ("decision", 0, len(DECISIONS) - 1),
                             ("policy_action", -1, NUM_ACTIONS - 1)):
        values = _array(result, field, batch, where)
        if not np.issubdtype(values.dtype, np.integer):
            raise PluginError(f"{where} gave {field} of dtype {values.dtype}; it must be integers (int64)")
        bad = np.flatnonzero((values < low) | (values > high))
        if len(bad):
            raise PluginError(f"{where} gave {field} {int(values[bad[0]])} at row {int(bad[0])}; it must be "
                              f"in {low}..{high}" + (f" ({', '.join(DECISIONS)})" if field == "decision" else ""))
    decision = np.asarray(result.decision)
    for field in ("p_lambda", "p_d"):
        values = _array(result, field, batch, where)
        if not np.issubdtype(values.dtype, np.floating):
            raise PluginError(f"{where} gave {field} of dtype {values.dtype}; it must be floats (NaN: absent)")
        bad = np.flatnonzero(~np.isnan(values) & ~((values >= 0) & (values <= 1)))
        if len(bad):
            raise PluginError(f"{where} gave {field} {float(values[bad[0]])} at row {int(bad[0])}; a "
                              f"probability is in [0, 1] (NaN: absent)")
        needs = NEEDS_P_D if field == "p_d" else NEEDS_P_LAMBDA
        bad = np.flatnonzero(np.isnan(values) & np.isin(decision, needs))
        if len(bad):
            raise PluginError(f"{where} gave {field} NaN at row {int(bad[0])} with decision "
                              f"{DECISIONS[int(decision[bad[0]])]}, which eq. 2 makes from {field}")
    p_lambda = np.asarray(result.p_lambda)
    if np.isnan(p_lambda).any() and not np.isnan(p_lambda).all():
        row = int(np.flatnonzero(np.isnan(p_lambda))[0])
        raise PluginError(f"{where} gave p_lambda NaN at row {row} beside rows with a probability: its "
                          f"policy gave NaN probabilities")
    return result


def _array(result: StepResult, field: str, batch: int, where: str) -> np.ndarray:
    values = getattr(result, field)
    if not isinstance(values, np.ndarray):
        raise PluginError(f"{where} gave {field} as {kind_of(values)}; it must be a numpy array of shape [{batch}]")
    if values.shape != (batch,):
        raise PluginError(f"{where} gave {field} of shape {values.shape} for {batch} slots; it must be ({batch},)")
    return values


class CheckedAgent:
    """A plug-in agent behind the ``Agent`` protocol, checked at every call.

    ``reset`` and ``act`` are the plug-in's; each ``StepResult`` passes ``check_step``, and a
    p_lambda given at one step and NaN at a later one is refused too (a policy that began
    to give NaN). Whatever the plug-in raises is one ``PluginError`` line."""

    def __init__(self, agent, spec: str):
        self.agent = agent
        self.spec = spec
        self.name: str = agent.name
        self._had_p_lambda = False

    def reset(self, slots: np.ndarray, episodes: list, scenes: list) -> None:
        self._call("reset", slots, episodes, scenes)

    def act(self, slots: np.ndarray, states: np.ndarray, uniforms: np.ndarray) -> StepResult:
        result = check_step(self._call("act", slots, states, uniforms), len(slots), self.spec)
        given = not np.isnan(result.p_lambda).all()
        if self._had_p_lambda and not given and len(slots):
            raise PluginError(f"agent {self.spec}: act gave p_lambda NaN at every row after giving "
                              f"probabilities before: its policy gave NaN probabilities")
        self._had_p_lambda |= given
        return result

    def _call(self, method: str, *args):
        try:
            return getattr(self.agent, method)(*args)
        except DitaevalError as err:
            raise PluginError(f"agent {self.spec}: {err}") from None
        except Exception as err:
            raise PluginError(f"agent {self.spec}: {method} raised {one_line(err)}{raised_where(err)}") from None


# -- one-line messages ----------------------------------------------------------------------------
def one_line(err: BaseException) -> str:
    """``Type: message`` of an exception, on one line (at most 200 characters of message)."""
    text = " ".join(str(err).split())
    return f"{type(err).__name__}: {text[:200]}" if text else type(err).__name__


def raised_where(err: BaseException) -> str:
    """`` (at FILE:LINE)``: the innermost frame of the plug-in's traceback."""
    frames = traceback.extract_tb(err.__traceback__)
    if not frames:
        return ""
    from ditaeval.io import portable_path

    return f" (at {portable_path(frames[-1].filename)}:{frames[-1].lineno})"


def kind_of(value: object) -> str:
    """How an error line names what a plug-in gave: ``None``, ``a float``, ``a mymodule.Thing``."""
    if value is None:
        return "None"
    kind = type(value)
    return f"a {kind.__qualname__}" if kind.__module__ == "builtins" else f"a {kind.__module__}.{kind.__qualname__}"
