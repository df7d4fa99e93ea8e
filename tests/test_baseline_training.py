"""The frame-map baselines trained and evaluated end to end: ``ditaeval train --agent
tdvn|scene-prior|savn|mjolnir-r``, the checkpoints ``run`` loads, the trainer's replay of
each network (equal to its collection), and SAVN's adaptation (the fast per-row form equal
to full weight copies; batched evaluation equal to its batch-1 reference)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from test_baselines import SPEC, E, small_networks
from typer.testing import CliRunner

from ditaeval.cli import app
from ditaeval.io import read_jsonl
from ditaeval.train.config import SMOKE
from ditaeval.train.state import Counters, TrainOptions, build_learner, build_setup

runner = CliRunner()
TRAIN, VAL = "FloorPlan1", "FloorPlan21"  # built-in scenes (train / val split)


def _train_args(agent: str, cache_dir: Path, out: Path) -> list[str]:
    return ["train", "--agent", agent, "--preset", "smoke", "--cache-dir", str(cache_dir), "--train-scenes", TRAIN,
            "--val-scenes", VAL, "--out", str(out)]


@pytest.mark.slow
@pytest.mark.parametrize("agent", ["tdvn", "scene-prior", "savn", "mjolnir-r"])
def test_a_trained_baseline_checkpoint_runs_and_its_records_do_not_depend_on_the_batch(agent, cache_dir, tmp_path):
    from ditaeval.agents.baselines.checkpoint import load_baseline

    out = tmp_path / agent
    trained = runner.invoke(app, [*_train_args(agent, cache_dir, out), "--episodes", "16"])  # any checkpoint
    assert trained.exit_code == 0, trained.output
    checkpoint = load_baseline(out / "policy.safetensors")
    assert checkpoint.network == agent
    training = checkpoint.metadata["training"]
    assert training["command"].startswith(f"ditaeval train --agent {agent} --preset smoke")
    # MJOLNIR's parent shaping is MJOLNIR-r's; the originals of the others reward success and steps only.
    assert training["config"]["parent_shaping"] == (agent == "mjolnir-r")
    assert (checkpoint.prior is not None) == (agent in ("scene-prior", "mjolnir-r"))
    assert (checkpoint.box_rule == "mean") == (agent == "mjolnir-r")
    records = {}
    for batch in (1, 7):
        run_out = tmp_path / f"run-{batch}"
        result = runner.invoke(app, ["run", "--agent", agent, "--policy", str(out / "policy.safetensors"),
                                     "--cache-dir", str(cache_dir), "--split", "val", "--scenes", VAL,
                                     "--per-scene", "7", "--batch-size", str(batch), "--out", str(run_out)])
        assert result.exit_code == 0, result.output
        records[batch] = (run_out / "episodes.jsonl").read_bytes()
    assert records[1] == records[7]
    assert len(read_jsonl(tmp_path / "run-7" / "episodes.jsonl")) == 7


@pytest.mark.slow
def test_baseline_agents_refuse_what_they_cannot_read(cache_dir, tmp_path):
    missing = runner.invoke(app, ["run", "--agent", "tdvn", "--policy", str(tmp_path / "none.safetensors"),
                                  "--cache-dir", str(cache_dir)])
    assert missing.exit_code != 0 and "no such policy checkpoint" in missing.output
    out = tmp_path / "tdvn"
    assert runner.invoke(app, [*_train_args("tdvn", cache_dir, out), "--episodes", "16"]).exit_code == 0
    wrong = runner.invoke(app, ["run", "--agent", "savn", "--policy", str(out / "policy.safetensors"),
                                "--cache-dir", str(cache_dir), "--split", "val", "--scenes", VAL, "--per-scene", "1",
                                "--out", str(tmp_path / "run")])
    assert wrong.exit_code != 0 and "holds a tdvn network, not savn" in wrong.output
    assert "Traceback" not in wrong.output


# -- the trainer's replay equals the collection ------------------------------------------------
def _collected(agent: str, cache_dir: Path, inner_lr: float | None = None):
    from ditaeval.train import rollout as rollouts_module
    from ditaeval.train import trainer

    config = SMOKE.with_overrides(num_envs=6, rollout_steps=20, parent_shaping=False)
    options = TrainOptions(agent=agent, config=config, out=Path("unused"), cache_dir=cache_dir,
                           train_scenes=[TRAIN], val_scenes=[VAL])
    torch.manual_seed(0)
    setup = build_setup(options)
    learner = build_learner(options, setup)
    if inner_lr is not None:  # large inner steps: the adaptation visibly changes the policy
        learner.policy.config = replace(learner.policy.config, inner_lr=inner_lr)
    learner.episodes.start(learner.episodes.rows, learner.rng)
    rollouts = [rollouts_module.collect_rollout(setup, learner, Counters(), config, False) for _ in range(2)]
    return trainer, learner, rollouts[-1]  # the second: its episodes began in the first


@pytest.mark.slow
@pytest.mark.parametrize("agent", ["tdvn", "mjolnir-r", "savn"])
def test_the_replay_of_a_rollout_equals_its_collection(agent, cache_dir):
    trainer, learner, rollout = _collected(agent, cache_dir, inner_lr=0.5 if agent == "savn" else None)
    actions = torch.from_numpy(np.stack(rollout.actions))
    for columns in (np.arange(6), np.array([4, 1])):  # the whole batch, and a PPO minibatch
        log_probs, values = trainer.replay(learner, rollout, columns)
        taken = log_probs.gather(2, actions[:, columns, None]).squeeze(-1)
        torch.testing.assert_close(taken, torch.stack(rollout.log_probs)[:, columns], atol=1e-5, rtol=0)
        torch.testing.assert_close(values, torch.stack(rollout.values)[:, columns], atol=1e-5, rtol=0)
    if agent == "savn":
        assert sum(due.sum() for due in learner.forward.due) > 0  # inner steps happened in the rollout
        learner.policy.zero_grad()
        log_probs.sum().backward()
        # The actor-critic loss reaches the learned loss through the inner steps (meta-learning).
        assert learner.policy.learned_loss_conv[0].weight.grad.abs().sum() > 0


# -- SAVN's adaptation ------------------------------------------------------------------------
def test_savn_rows_meta_gradient_equals_full_weight_copies():
    """An inner step with ``create_graph`` in the per-row form passes the outer loss's
    gradient to every weight but the LSTM's two matrices as ``Savn.adapt`` on full per-row
    copies does (the matrices' second-order term is the one left out)."""
    from ditaeval.agents.baselines.savn import SavnConfig, SavnEpisodes, SavnRows

    model = small_networks(seed=4)["savn"].train()
    model.config = SavnConfig(visual=model.visual_config, inner_lr=0.5)
    rows, g = 3, torch.Generator().manual_seed(6)
    frames, targets = torch.rand(rows, 9, SPEC.dim, generator=g), torch.randn(rows, E, generator=g)
    probs = torch.softmax(torch.randn(rows, 9, 6, generator=g), dim=2)

    def gradients(loss):
        model.zero_grad()
        loss.backward()
        return {name: p.grad.clone() for name, p in model.named_parameters() if p.grad is not None}

    weights, hidden, interactions, loss = model.episode_weights(rows), model.initial_state(rows), [], 0.0
    for t in range(9):
        if t == 6:
            weights = model.adapt(weights, torch.stack(interactions, 1), torch.ones(rows, dtype=torch.bool), True)
        logits, value, hidden = model(frames[:, t], targets, probs[:, t], hidden, weights)
        interactions.append(model.interaction(hidden[0], logits))
        loss = loss + logits.sum() + value.sum()
    literal = gradients(loss)

    fast = SavnRows(model)
    episodes, memory, loss = fast.start(rows), model.initial_state(rows), 0.0
    hidden = memory
    for t in range(9):
        if t == 6:
            window = [(frames[:, s], targets, probs[:, s]) for s in range(6)]
            episodes = fast.adapted(episodes, window, memory, create_graph=True)
        logits, value, hidden = fast.step(fast.weights(episodes), episodes.up, episodes.down, frames[:, t], targets,
                                          probs[:, t], hidden)
        loss = loss + logits.sum() + value.sum()
        episodes = SavnEpisodes(episodes.small, episodes.up, episodes.down, episodes.steps + 1, episodes.adaptations)
    per_row = gradients(loss)
    assert per_row["learned_loss_conv.0.weight"].abs().sum() > 0
    assert set(per_row) == set(literal)
    for name, value in literal.items():
        if name not in ("lstm.weight_ih", "lstm.weight_hh"):
            torch.testing.assert_close(per_row[name], value, atol=1e-5, rtol=1e-4, msg=name)


def test_savn_rows_equal_full_weight_copies():
    """The per-row form (small tensors + low-rank LSTM updates) gives what ``Savn.forward``
    on full per-row weights with ``Savn.adapt`` gives."""
    import torch.nn.functional as F

    from ditaeval.agents.baselines.savn import SavnConfig, SavnRows

    model = small_networks(seed=4)["savn"].eval()
    model.config = SavnConfig(visual=model.visual_config, inner_lr=0.5)
    rows, steps = 3, 26
    g = torch.Generator().manual_seed(5)
    frames, targets = torch.rand(rows, steps, SPEC.dim, generator=g), torch.randn(rows, E, generator=g)

    weights, hidden, probs = model.episode_weights(rows), model.initial_state(rows), torch.zeros(rows, 6)
    interactions, full = [], []
    taken, adaptations = torch.zeros(rows, dtype=torch.long), torch.zeros(rows, dtype=torch.long)
    for t in range(steps):
        logits, _, hidden = model(frames[:, t], targets, probs, hidden, weights)
        full.append(logits.detach())
        probs = F.softmax(logits, 1).detach()
        interactions.append(model.interaction(hidden[0], logits))
        taken += 1
        due = model.adaptation_due(taken, adaptations, torch.zeros(rows, dtype=torch.bool))
        if due.any():
            weights = model.adapt(weights, torch.stack(interactions[-6:], 1), due, False)
            hidden, adaptations = (hidden[0].detach(), hidden[1].detach()), adaptations + due.long()

    fast = SavnRows(model)
    episodes, hidden, probs = fast.start(rows), model.initial_state(rows), torch.zeros(rows, 6)
    window, window_memory, out = [], hidden, []
    with torch.no_grad():
        for t in range(steps):
            logits, _, hidden = fast.step(fast.weights(episodes), episodes.up, episodes.down, frames[:, t],
                                                targets, probs, hidden)
            window.append((frames[:, t], targets, probs))
            out.append(logits)
            probs = F.softmax(logits, 1)
            episodes.steps += 1
            if int(episodes.steps[0]) % 6 == 0 and int(episodes.adaptations[0]) < 4:
                episodes = fast.adapted(episodes, window[-6:], window_memory, create_graph=False)
                window, window_memory = [], hidden
    assert int(episodes.adaptations[0]) == 4
    for got, want in zip(out, full, strict=True):
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(out[-1], model(frames[:, -1], targets, probs, hidden)[0])  # it did adapt


@pytest.mark.slow
def test_savn_batched_evaluation_equals_its_batch_one_reference(cache_dir, tmp_path):
    """12 episodes: the batched agent (per-row low-rank adaptation, 8 slots) takes exactly the
    actions of the literal reference (full weight copies, ``forward_reference``, one episode at
    a time)."""
    from ditaeval.agents.baselines.agent import BaselineAgent, training_network
    from ditaeval.agents.mjolnir.embeddings import world_embeddings
    from ditaeval.agents.mjolnir.relations import RelationPrior
    from ditaeval.evaluate.rollout import evaluate_episodes, evaluate_episodes_reference
    from ditaeval.world.episodes import sample_episodes
    from ditaeval.world.source import World

    world = World.open(None, cache_dir)
    embeddings = world_embeddings(world)
    torch.manual_seed(3)
    model = training_network("savn", world.load(VAL), embeddings, RelationPrior.for_world(world, [TRAIN]).adjacency)
    with torch.no_grad():  # sharper logits, large inner steps: adaptation changes actions
        model.actor_linear.weight.mul_(30.0)
    specs = sample_episodes(world, [VAL], 12, 1)

    def actions(lr: float, literal: bool) -> list[list[int]]:
        model.config = replace(model.config, inner_lr=lr)
        agent = BaselineAgent(1 if literal else 8, model, embeddings, "savn")
        if literal:
            agent.use_literal_networks()
            records = evaluate_episodes_reference(world, specs, agent)
        else:
            records = evaluate_episodes(world, specs, agent, 8)
        return [[step["action"] for step in record["steps"]] for record in records]

    batched = actions(0.5, literal=False)
    assert batched == actions(0.5, literal=True)
    assert sum(len(a) > 6 for a in batched) >= 5  # episodes that lived past an inner step
    assert batched != actions(0.0, literal=False)  # and the inner steps changed what they did


@pytest.mark.slow
@pytest.mark.parametrize("agent", ["mjolnir-r", "scene-prior"])
def test_evaluation_computes_each_detection_pattern_once_and_equals_the_reference(agent, cache_dir, monkeypatch):
    """The batched MJOLNIR-r / Scene Prior agent reads what its GCN takes from a detection
    pattern from a ``DetectionPartTable`` (each pattern computed once) and takes the literal
    reference's actions on 20 episodes."""
    from ditaeval.agents.baselines.agent import BaselineAgent, training_network
    from ditaeval.agents.mjolnir.embeddings import world_embeddings
    from ditaeval.agents.mjolnir.relations import RelationPrior
    from ditaeval.evaluate.rollout import evaluate_episodes, evaluate_episodes_reference
    from ditaeval.world.episodes import sample_episodes
    from ditaeval.world.source import World

    world = World.open(None, cache_dir)
    embeddings = world_embeddings(world)
    torch.manual_seed(4)
    model = training_network(agent, world.load(VAL), embeddings,
                             RelationPrior.for_world(world, [TRAIN]).adjacency).eval()
    specs = sample_episodes(world, [VAL], 20, 1)
    computed = []
    owner, name = (model.graph, "invariant_detection_part") if agent == "mjolnir-r" else (model, "invariant_graph")
    compute = getattr(owner, name)
    monkeypatch.setattr(owner, name, lambda patterns: computed.append(patterns.clone()) or compute(patterns))
    batched_agent = BaselineAgent(8, model, embeddings, agent)
    batched = evaluate_episodes(world, specs, batched_agent, 8)
    patterns = torch.cat(computed)
    assert len(torch.unique(patterns, dim=0)) == len(patterns) > 0  # none computed twice
    literal_agent = BaselineAgent(1, model, embeddings, agent)
    literal_agent.use_literal_networks()
    literal = evaluate_episodes_reference(world, specs, literal_agent)
    assert [[s["action"] for s in r["steps"]] for r in batched] == [[s["action"] for s in r["steps"]] for r in literal]
    for a, b in zip(batched, literal, strict=True):
        np.testing.assert_allclose([s["p_lambda"] for s in a["steps"]], [s["p_lambda"] for s in b["steps"]],
                                   atol=1e-5)


@pytest.mark.slow
def test_train_episodes_overrides_the_presets_budget(cache_dir, tmp_path):
    out = tmp_path / "short"
    result = runner.invoke(app, [*_train_args("tdvn", cache_dir, out), "--episodes", "16"])
    assert result.exit_code == 0, result.output
    training = json.loads((out / "training.json").read_text())
    assert training["training"]["config"]["total_episodes"] == 16
    assert " --episodes 16 " in training["training"]["command"]
    assert 16 <= training["steps"]["episodes"] < SMOKE.total_episodes


@pytest.mark.slow
def test_an_interrupted_savn_training_resumes_exactly(cache_dir, tmp_path):
    """The episodes' adaptations (changes, low-rank terms, the open windows) are part of the
    resume state: an interrupted SAVN training goes on to the same files."""
    from ditaeval.train.trainer import train

    def options(out: Path, resume: bool = False) -> TrainOptions:
        return TrainOptions(agent="savn", config=SMOKE.with_overrides(parent_shaping=False), out=out, seed=2,
                            resume=resume, command="test", cache_dir=cache_dir, train_scenes=[TRAIN],
                            val_scenes=[VAL])

    straight, interrupted = tmp_path / "straight", tmp_path / "interrupted"
    train(options(straight))

    def stop_after_first_validation(event: dict) -> None:
        if "validation" in event:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(options(interrupted), stop_after_first_validation)
    train(options(interrupted, resume=True))
    for name in ("policy.safetensors", "logs/train.jsonl", "logs/val.jsonl"):
        assert (interrupted / name).read_bytes() == (straight / name).read_bytes(), name
