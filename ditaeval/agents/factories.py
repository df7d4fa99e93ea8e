"""The shipped agents as plug-in factories: ``--agent ditaeval.agents.factories:dita`` is
``--agent dita`` through the plug-in path (``agents/plugins.py``), the same records byte for
byte (tested), and each factory here is a worked example of the signature (docs/PLUGINS.md)::

    factory(num_slots, checkpoints, threshold, device, options) -> Agent

num_slots: the slots B the runner steps together; checkpoints: the ``--policy`` / ``--judge``
paths given (kind -> Path; a missing kind: the shipped file, as ``registry.resolve_checkpoints``);
threshold: eq. 2's fusion threshold (dita only); device: ``cpu`` (the shipped agents run
on the CPU); options: the ``--agent-option KEY=VALUE`` pairs (the shipped agents take none).
"""

from __future__ import annotations

from pathlib import Path

from ditaeval.agents.base import Agent
from ditaeval.agents.registry import check_shipped_settings, make_agent, resolve_checkpoints


def shipped(name: str, num_slots: int, checkpoints: dict[str, Path], threshold: float,
            device: str = "cpu", options: dict[str, str] | None = None) -> Agent:
    """The shipped agent ``name`` (``registry.AGENT_NAMES``), built as ``--agent NAME`` builds it."""
    check_shipped_settings(name, device, options)
    resolved = resolve_checkpoints(name, checkpoints.get("policy"), checkpoints.get("judge"))
    return make_agent(name, num_slots, resolved, threshold)


def dita(num_slots: int, checkpoints: dict[str, Path], threshold: float, device: str = "cpu",
         options: dict[str, str] | None = None) -> Agent:
    """DITA: MJOLNIR-o's policy, the judge and eq. 2 (``--agent dita``)."""
    return shipped("dita", num_slots, checkpoints, threshold, device, options)


def mjolnir_o(num_slots: int, checkpoints: dict[str, Path], threshold: float, device: str = "cpu",
              options: dict[str, str] | None = None) -> Agent:
    """MJOLNIR-o's policy alone (``--agent mjolnir-o``)."""
    return shipped("mjolnir-o", num_slots, checkpoints, threshold, device, options)


def mjolnir_o_oracle_stop(num_slots: int, checkpoints: dict[str, Path], threshold: float, device: str = "cpu",
                          options: dict[str, str] | None = None) -> Agent:
    """MJOLNIR-o's moves, Done exactly where the target is visible (``--agent mjolnir-o+oracle-stop``)."""
    return shipped("mjolnir-o+oracle-stop", num_slots, checkpoints, threshold, device, options)


def tdvn(num_slots: int, checkpoints: dict[str, Path], threshold: float, device: str = "cpu",
         options: dict[str, str] | None = None) -> Agent:
    """Target-driven visual navigation (``--agent tdvn``)."""
    return shipped("tdvn", num_slots, checkpoints, threshold, device, options)


def scene_prior(num_slots: int, checkpoints: dict[str, Path], threshold: float, device: str = "cpu",
                options: dict[str, str] | None = None) -> Agent:
    """Scene Prior (``--agent scene-prior``)."""
    return shipped("scene-prior", num_slots, checkpoints, threshold, device, options)


def savn(num_slots: int, checkpoints: dict[str, Path], threshold: float, device: str = "cpu",
         options: dict[str, str] | None = None) -> Agent:
    """SAVN (``--agent savn``)."""
    return shipped("savn", num_slots, checkpoints, threshold, device, options)


def mjolnir_r(num_slots: int, checkpoints: dict[str, Path], threshold: float, device: str = "cpu",
              options: dict[str, str] | None = None) -> Agent:
    """MJOLNIR-r (``--agent mjolnir-r``)."""
    return shipped("mjolnir-r", num_slots, checkpoints, threshold, device, options)


def servo(num_slots: int, checkpoints: dict[str, Path], threshold: float, device: str = "cpu",
          options: dict[str, str] | None = None) -> Agent:
    """The hand-coded servo (``--agent servo``; ``--judge``: its stop thresholds)."""
    return shipped("servo", num_slots, checkpoints, threshold, device, options)


def random(num_slots: int, checkpoints: dict[str, Path], threshold: float, device: str = "cpu",
           options: dict[str, str] | None = None) -> Agent:
    """Uniform over the six actions (``--agent random``)."""
    return shipped("random", num_slots, checkpoints, threshold, device, options)


def oracle(num_slots: int, checkpoints: dict[str, Path], threshold: float, device: str = "cpu",
           options: dict[str, str] | None = None) -> Agent:
    """A shortest path, then Done (``--agent oracle``)."""
    return shipped("oracle", num_slots, checkpoints, threshold, device, options)
