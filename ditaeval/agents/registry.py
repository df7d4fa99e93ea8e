"""The registry: every shipped agent's name, the checkpoints it loads by default, where
shipped ones are found, and how an agent is made from its name.

Torch-free on purpose: commands check an agent name and resolve its checkpoint files
before anything heavy is imported; ``make_agent`` / ``build_agent`` import the agent's
family (``mjolnir/``, ``judge/``, ``baselines/``, ``servo/``) only when it is made. A new
agent lives in its family's folder and takes one line here (its name, its checkpoints)
and one branch of ``build_agent``; a paper agent trained another way takes one line of
``LEVER_AGENTS``.
"""

from __future__ import annotations

from pathlib import Path

import ditaeval
from ditaeval.agents.baselines import BASELINE_AGENTS  # the paper's Table 1 baselines on the frame map
from ditaeval.agents.judge.control import DEFAULT_THRESHOLD
from ditaeval.errors import DitaevalError
from ditaeval.world.source import World

PAPER_AGENTS = ("dita", "mjolnir-o", "mjolnir-o+oracle-stop", *BASELINE_AGENTS, "servo", "random", "oracle")
# Not in the paper: a paper agent trained with a navigation lever (reports/navigation/). Name ->
# (the paper agent it is built as, its checkpoint folder, the lever's `ditaeval train` settings).
HORIZON = "--set long_horizon_share=0.5"
LEVER_AGENTS: dict[str, tuple[str, str, str]] = {
    "mjolnir-o+horizon": ("mjolnir-o", "mjolnir-o+horizon", HORIZON),
    "mjolnir-o+horizon+oracle-stop": ("mjolnir-o+oracle-stop", "mjolnir-o+horizon", HORIZON),
    "dita+horizon": ("dita", "dita+horizon", HORIZON),
}
AGENT_NAMES = (*PAPER_AGENTS, *LEVER_AGENTS)
# Checkpoints each paper agent loads by default, relative to the checkpoints folder.
PAPER_CHECKPOINTS: dict[str, dict[str, str]] = {
    "dita": {"policy": "dita/policy.safetensors", "judge": "dita/judge.safetensors"},
    "mjolnir-o": {"policy": "mjolnir-o/policy.safetensors"},
    "mjolnir-o+oracle-stop": {"policy": "mjolnir-o/policy.safetensors"},
    **{name: {"policy": f"{name}/policy.safetensors"} for name in BASELINE_AGENTS},
    "servo": {"judge": "servo/stop.safetensors"},  # its calibrated stop thresholds
    "random": {},
    "oracle": {},
}
# A lever agent loads its paper agent's files from its own folder.
DEFAULT_CHECKPOINTS: dict[str, dict[str, str]] = {
    **PAPER_CHECKPOINTS,
    **{name: {kind: f"{folder}/{Path(relative).name}" for kind, relative in PAPER_CHECKPOINTS[paper].items()}
       for name, (paper, folder, _) in LEVER_AGENTS.items()},
}
TRAIN_HINT = {"dita": "ditaeval train --agent dita --preset reduced --out checkpoints/dita",
              "mjolnir-o": "ditaeval train --agent mjolnir-o --preset reduced "
                           "--out checkpoints/mjolnir-o",
              **{name: f"ditaeval train --agent {name} --preset reduced --out checkpoints/{name}"
                 for name in BASELINE_AGENTS},
              "servo": "ditaeval checkpoints calibrate-servo --out checkpoints/servo/stop.safetensors",
              **{folder: f"ditaeval train --agent {paper.removesuffix('+oracle-stop')} --preset reduced "
                         f"{settings} --out checkpoints/{folder}"
                 for paper, folder, settings in LEVER_AGENTS.values()}}


def paper_agent(name: str) -> str:
    """The paper agent that ``name`` is built as: itself, or a lever agent's (``LEVER_AGENTS``)."""
    return LEVER_AGENTS[name][0] if name in LEVER_AGENTS else name


FRAME_FEATURE_AGENTS = tuple(name for name in AGENT_NAMES  # the judge / the network reads the frame map
                             if paper_agent(name) in ("dita", *BASELINE_AGENTS))


def checkpoint_roots() -> list[Path]:
    """Where shipped checkpoints are looked up: the repository's, then the CWD's."""
    return [Path(ditaeval.__file__).resolve().parents[1] / "checkpoints", Path.cwd() / "checkpoints"]


def resolve_checkpoints(agent: str, policy: Path | None = None,
                        judge: Path | None = None) -> dict[str, Path]:
    """The checkpoint files the agent needs: the given paths, else the shipped ones.

    A plug-in (``agents/plugins.py``) gets the paths given, and only those."""
    given = {"policy": policy, "judge": judge}
    if agent not in AGENT_NAMES:
        from ditaeval.agents.plugins import target_of

        target_of(agent, known=AGENT_NAMES)  # an unknown name is refused here
        for kind, path in given.items():
            if path is not None and not Path(path).is_file():
                raise DitaevalError(f"{path}: no such {kind} checkpoint")
        return {kind: Path(path) for kind, path in given.items() if path is not None}
    needed = DEFAULT_CHECKPOINTS[agent]
    extra = [kind for kind, path in given.items() if path is not None and kind not in needed]
    if extra:
        raise DitaevalError(f"--{extra[0]} does not apply to agent {agent} "
                            f"(it uses {', '.join(needed) or 'no checkpoint'})")
    resolved = {}
    for kind, relative in needed.items():
        if given[kind] is not None:
            path = Path(given[kind])
            if not path.is_file():
                raise DitaevalError(f"{path}: no such {kind} checkpoint")
        else:
            candidates = [root / relative for root in checkpoint_roots()]
            path = next((c for c in candidates if c.is_file()), None)
            if path is None:
                folder = relative.split("/")[0]
                raise DitaevalError(
                    f"no {kind} checkpoint checkpoints/{relative} for agent {agent}; make it with "
                    f"`{TRAIN_HINT[folder]}` or pass --{kind} PATH")
        resolved[kind] = path
    return resolved


def make_agent(name: str, num_slots: int, checkpoints: dict[str, Path], threshold: float,
               device: str = "cpu", options: dict[str, str] | None = None):
    """The agent ``name`` for ``num_slots`` slots: a shipped one (``build_agent``;
    torch), or a plug-in's (``plugins.make_plugin_agent``: ``package.module:factory`` or an
    installed entry point), which alone takes ``device`` and ``options``."""
    if name not in AGENT_NAMES:
        from ditaeval.agents.plugins import make_plugin_agent

        return make_plugin_agent(name, num_slots, checkpoints, threshold, device, options, known=AGENT_NAMES)
    check_shipped_settings(name, device, options)
    return build_agent(name, num_slots, policy=checkpoints.get("policy"),
                       judge=checkpoints.get("judge"), threshold=threshold)


def check_shipped_settings(name: str, device: str = "cpu", options: dict[str, str] | None = None) -> None:
    """Refuse a device or agent options for a shipped agent: they evaluate on the CPU and take none."""
    if options:
        raise DitaevalError(f"--agent-option {next(iter(options))}=... applies to plug-in agents; agent "
                            f"{name} takes no options")
    if device != "cpu":
        raise DitaevalError(f"--device {device}: agent {name} evaluates on cpu (a plug-in may use another device)")


def check_frame_features(agent: str, world: World, scene_names: list[str]) -> None:
    """Refuse, in one line, an agent whose judge needs frame features the scenes lack."""
    if agent not in FRAME_FEATURE_AGENTS:
        return
    lacking = [name for name in scene_names if world.load(name).frame_features is None]
    if lacking:
        others = ", ".join(a for a in AGENT_NAMES if a not in FRAME_FEATURE_AGENTS)
        raise DitaevalError(
            f"agent {agent} cannot run on {world.describe_short()}: its "
            f"{'judge' if paper_agent(agent) == 'dita' else 'network'} needs frame features "
            f"(resnet18_featuremap.hdf5) and {lacking[0]}"
            f"{f' (and {len(lacking) - 1} more)' if len(lacking) > 1 else ''} has none; "
            f"agents that run there: {others}")


def build_agent(name: str, num_slots: int, policy=None, judge=None,
                threshold: float = DEFAULT_THRESHOLD, box_rule: str | None = None):
    """An ``Agent`` for ``num_slots`` slots.

    policy / judge: a checkpoint path, a loaded ``PolicyCheckpoint`` / ``JudgeCheckpoint``,
    or a network (``MjolnirO`` / ``Judge``; box rule then defaults to ``largest``).
    box_rule: overrides the checkpoints' box rule (ablation). threshold: eq. 2's.
    """
    from ditaeval.agents.base import OracleAgent, RandomAgent

    if name in LEVER_AGENTS:
        agent = build_agent(paper_agent(name), num_slots, policy, judge, threshold, box_rule)
        agent.name = name  # its records, tables and viewer call it by its own name
        return agent
    if name == "random":
        return RandomAgent(num_slots)
    if name == "oracle":
        return OracleAgent(num_slots)
    if name == "servo":  # judge: the servo's stop-threshold file (its stop rule)
        from ditaeval.agents.servo.checkpoint import servo_agent

        return servo_agent(num_slots, judge)
    if name not in AGENT_NAMES:
        raise DitaevalError(f"unknown agent {name!r}: use one of {', '.join(AGENT_NAMES)}")
    if name in BASELINE_AGENTS:  # policy: a baseline checkpoint (or its path)
        from ditaeval.agents.baselines.agent import baseline_agent

        return baseline_agent(name, num_slots, policy, box_rule)
    from ditaeval.agents.mjolnir.agent import OracleStopAgent, PolicyAgent, as_policy

    model, encoder = as_policy(policy, box_rule)
    if name == "mjolnir-o":
        return PolicyAgent(num_slots, model, encoder)
    if name == "mjolnir-o+oracle-stop":
        return OracleStopAgent(num_slots, model, encoder)
    from ditaeval.agents.judge.agent import DitaAgent, as_judge

    judge_model, judge_encoder = as_judge(judge, model, box_rule)
    return DitaAgent(num_slots, model, encoder, judge_model, judge_encoder, threshold)
