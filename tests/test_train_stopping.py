"""Stopping a training: SIGTERM / Ctrl-C save the state and stop; the state is also saved
between validations when due; a run resumed from any of these ends as one never stopped."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from cli_checks import training_files
from safetensors.torch import load_file

from ditaeval.io import read_jsonl
from ditaeval.train.config import SMOKE
from ditaeval.train.distributed import run_processes
from ditaeval.train.resume import load_resume
from ditaeval.train.state import TrainOptions
from ditaeval.train.stopping import SaveSchedule, Stopped, StopSignals
from ditaeval.train.trainer import train

SCENE = "FloorPlan227"
# Validations at 32 and at the end: updates 1-3 lie between validations (8 envs x 8 steps
# give a handful of episodes an update).
CONFIG = SMOKE.with_overrides(total_episodes=48, val_interval_episodes=32)


def _options(reference_data: Path, cache_dir: Path, out: Path, resume: bool = False,
             save_every_seconds: float | None = None) -> TrainOptions:
    return TrainOptions(agent="mjolnir-o", config=CONFIG, out=out, seed=5, resume=resume, command="test",
                        data_dir=reference_data, cache_dir=cache_dir, train_scenes=[SCENE], val_scenes=[SCENE],
                        save_every_seconds=save_every_seconds)


def _dita_options(tiny_data: Path, cache_dir: Path, out: Path, resume: bool = False,
                  save_every_seconds: float | None = None) -> TrainOptions:
    """DITA: the judge learns from the first update on (a buffer of 4), beside the policy."""
    return TrainOptions(agent="dita", config=CONFIG.with_overrides(judge_buffer=4), out=out, seed=5,
                        resume=resume, command="test", data_dir=tiny_data, cache_dir=cache_dir,
                        train_scenes=["FloorPlan227"], val_scenes=["FloorPlan231"],
                        save_every_seconds=save_every_seconds)


def _saved_update(out: Path) -> int:
    return json.loads(load_resume(out / "resume.pt")["counters"])["updates"]


@pytest.fixture(scope="module")
def straight(reference_data, cache_dir, tmp_path_factory) -> Path:
    """An uninterrupted run: what every stopped and resumed run must end as."""
    out = tmp_path_factory.mktemp("stopping") / "straight"
    train(_options(reference_data, cache_dir, out))
    validated = [line["update"] for line in read_jsonl(out / "logs" / "val.jsonl")]
    assert len(validated) == 2 and validated[0] > 3, validated  # updates 1-3 lie before the first
    return out


@pytest.mark.slow
@pytest.mark.xdist_group("stopping-straight")  # its straight run
def test_sigterm_saves_the_state_after_its_update_and_the_resumed_run_ends_as_one_never_stopped(
        straight, reference_data, cache_dir, tmp_path):
    out = tmp_path / "stopped"

    def sigterm_during_update_2(event: dict) -> None:
        if event.get("update") == 2:
            os.kill(os.getpid(), signal.SIGTERM)  # the real signal, at a known point

    before = signal.getsignal(signal.SIGTERM)
    with StopSignals() as stop_requested, pytest.raises(Stopped) as stopped:
        train(_options(reference_data, cache_dir, out), sigterm_during_update_2, stop_requested)
    assert signal.getsignal(signal.SIGTERM) is before  # the handler is the caller's again
    assert stopped.value.exit_code == 128 + signal.SIGTERM
    assert str(stopped.value).startswith("stopped by SIGTERM at ")
    assert str(stopped.value).endswith("(update 2); the training state is saved: continue with --resume")
    # Saved where it stopped, between validations (none of them saved it: at validations only).
    assert _saved_update(out) == 2
    assert not read_jsonl(out / "logs" / "val.jsonl")
    train(_options(reference_data, cache_dir, out, resume=True))
    assert training_files(out) == training_files(straight)


@pytest.mark.slow
@pytest.mark.xdist_group("stopping-straight")  # its straight run
def test_the_state_is_saved_between_validations_when_due_and_a_hard_stop_resumes_from_it(
        straight, reference_data, cache_dir, tmp_path):
    out = tmp_path / "killed"

    def ctrl_c_at_update_3(event: dict) -> None:  # before update 3's own save: as a kill then
        if event.get("update") == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(_options(reference_data, cache_dir, out, save_every_seconds=0.0), ctrl_c_at_update_3)
    assert _saved_update(out) == 2  # saved after every update: the last one before the stop
    train(_options(reference_data, cache_dir, out, resume=True))
    assert training_files(out) == training_files(straight)


@pytest.mark.slow
def test_dita_saved_between_validations_resumes_its_judge_and_its_log_exactly(tiny_data, cache_dir, tmp_path):
    """The judge's weights, optimizer and buffer are in the state saved between validations,
    and the judge lines the cut-off update had written are dropped on resume (a judge line
    carries the update before its own)."""
    straight = tmp_path / "straight"
    train(_dita_options(tiny_data, cache_dir, straight))
    validated = [line["update"] for line in read_jsonl(straight / "logs" / "val.jsonl")]
    assert validated[0] > 3, validated  # updates 1-3 lie before the first validation
    out = tmp_path / "killed"

    def ctrl_c_at_update_3(event: dict) -> None:
        if event.get("update") == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(_dita_options(tiny_data, cache_dir, out, save_every_seconds=0.0), ctrl_c_at_update_3)
    assert _saved_update(out) == 2
    written = read_jsonl(out / "logs" / "judge.jsonl")
    assert any(line["update"] == 2 for line in written), "the cut-off update should have trained the judge"
    train(_dita_options(tiny_data, cache_dir, out, resume=True))
    assert training_files(out) == training_files(straight)


def test_the_save_schedule_counts_seconds_since_the_last_save():
    assert not SaveSchedule(None).due()  # at validations only
    assert SaveSchedule(0.0).due()
    schedule = SaveSchedule(3600.0)
    assert not schedule.due()
    schedule.last -= 3600.0
    assert schedule.due()
    schedule.saved()
    assert not schedule.due()


def test_a_second_signal_stops_at_once_and_a_repeat_of_the_first_is_the_same_request():
    with StopSignals() as stop_requested:
        stop_requested.REPEAT_SECONDS = 0.3  # the default 2 s, shortened for the test
        assert stop_requested() is None
        os.kill(os.getpid(), signal.SIGINT)
        assert stop_requested() == "SIGINT"
        os.kill(os.getpid(), signal.SIGINT)  # as a terminal's Ctrl-C forwarded by a launcher
        time.sleep(0.05)
        assert stop_requested() == "SIGINT"
        time.sleep(0.3)
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1)  # the handler runs here at the latest


def _sigterm_after_the_first_update(command: list[str], log: Path) -> str:
    """Start ``command``, send it SIGTERM once ``log`` holds an update's line, and return its
    stderr after it exited with 143."""
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (log.is_file() and log.read_text()) and time.monotonic() < deadline:
        time.sleep(0.2)
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 143, stderr
    return stderr


@pytest.mark.slow
def test_sigterm_to_ditaeval_train_exits_143_with_one_line_and_the_state_saved(reference_data, cache_dir, tmp_path):
    out = tmp_path / "cli"
    command = [sys.executable, "-m", "ditaeval", "train", "--agent", "mjolnir-o", "--preset", "smoke",
               "--episodes", "100000", "--data-dir", str(reference_data), "--cache-dir", str(cache_dir),
               "--train-scenes", SCENE, "--val-scenes", SCENE, "--save-every", "3600", "--out", str(out)]
    log = out / "logs" / "train.jsonl"
    stderr = _sigterm_after_the_first_update(command, log)
    lines = stderr.strip().splitlines()
    assert sum(line.startswith("SIGTERM: stopping after this update") for line in lines) == 1, stderr
    assert lines[-1].startswith("interrupted: stopped by SIGTERM at "), stderr
    assert lines[-1].endswith("the training state is saved: continue with --resume")
    assert "Traceback" not in stderr
    # Nothing trained is lost: the state holds every update the log shows.
    assert _saved_update(out) == len(read_jsonl(log)) >= 1


@pytest.mark.slow
@pytest.mark.xdist_group("stopping-straight")  # its straight run
def test_sigterm_to_nproc_reaches_every_rank_once_and_they_stop_together(straight, reference_data, cache_dir,
                                                                         tmp_path):
    out = tmp_path / "two"

    def sigterm_to_the_parent(event: dict) -> None:  # as `kill PID` of `ditaeval train --nproc 2`
        if event.get("update") == 1 and os.environ["RANK"] == "0":
            os.kill(os.getppid(), signal.SIGTERM)

    def stoppable_train(options: TrainOptions) -> None:
        assert os.getpgrp() == os.getpid()  # a group of its own: only the parent signals it
        with StopSignals() as stop_requested:
            train(options, sigterm_to_the_parent, stop_requested)

    with pytest.raises(Stopped, match=r"^stopped by SIGTERM at \d+ episodes") as stopped:
        run_processes(2, stoppable_train, _options(reference_data, cache_dir, out), "cpu")
    assert stopped.value.exit_code == 143
    stopped_at = _saved_update(out)
    assert 1 <= stopped_at < len(read_jsonl(straight / "logs" / "train.jsonl"))
    assert len(read_jsonl(out / "logs" / "train.jsonl")) == stopped_at
    # Resumed on one process, it ends as the single process's run (to float rounding).
    train(_options(reference_data, cache_dir, out, resume=True))
    whole, resumed = load_file(straight / "policy.safetensors"), load_file(out / "policy.safetensors")
    for key, tensor in whole.items():
        assert (tensor - resumed[key]).abs().max() <= 1e-5, key


def test_the_command_line_reports_a_stop_in_one_line_with_its_exit_code(capsys):
    import typer

    from ditaeval.cliutil import user_errors

    def raising(error: BaseException):
        @user_errors
        def command() -> None:
            raise error
        with pytest.raises(typer.Exit) as exited:
            command()
        return exited.value.exit_code, capsys.readouterr().err

    assert raising(Stopped("stopped by SIGTERM at 5 episodes (update 1)", "SIGTERM")) == (
        143, "interrupted: stopped by SIGTERM at 5 episodes (update 1); the training state is saved: continue "
             "with --resume\n")
    assert raising(KeyboardInterrupt()) == (
        130, "interrupted: finished work is saved; rerun with --resume where the command has it\n")


@pytest.mark.slow
def test_a_second_sigterm_to_nproc_stops_every_rank_at_once(reference_data, cache_dir, tmp_path):
    out = tmp_path / "twice"

    def sigterm_twice_to_the_parent(event: dict) -> None:
        if event.get("update") == 1 and os.environ["RANK"] == "0":
            os.kill(os.getppid(), signal.SIGTERM)
            time.sleep(StopSignals.REPEAT_SECONDS + 0.5)  # a second request, not the first delivered twice
            os.kill(os.getppid(), signal.SIGTERM)
            time.sleep(5)  # the second signal stops this rank here

    def stoppable_train(options: TrainOptions) -> None:
        with StopSignals() as stop_requested:
            train(options, sigterm_twice_to_the_parent, stop_requested)

    started = time.monotonic()
    with pytest.raises(KeyboardInterrupt) as stopped:
        run_processes(2, stoppable_train, _options(reference_data, cache_dir, out), "cpu")
    assert not isinstance(stopped.value, Stopped)  # at once: not after the update with a save
    assert time.monotonic() - started < 60
    assert not (out / "resume.pt").exists()  # nothing was due: validations only, none reached


@pytest.mark.slow
def test_sigterm_to_a_local_sweep_train_stops_its_seed_with_the_state_saved(reference_data, cache_dir, tmp_path):
    out = tmp_path / "sweep"
    command = [sys.executable, "-m", "ditaeval", "sweep", "train", "--agent", "mjolnir-o", "--preset", "smoke",
               "--episodes", "100000", "--seeds", "3,4", "--data-dir", str(reference_data), "--cache-dir",
               str(cache_dir), "--train-scenes", SCENE, "--val-scenes", SCENE, "--save-every", "3600",
               "--out", str(out)]
    log = out / "seed-3" / "logs" / "train.jsonl"
    stderr = _sigterm_after_the_first_update(command, log)
    last = stderr.strip().splitlines()[-1]
    assert last.startswith("interrupted: seed 3 stopped by SIGTERM at "), stderr
    assert last.endswith("; what is trained is saved: rerun the same command to go on"), stderr
    assert "Traceback" not in stderr
    assert _saved_update(out / "seed-3") == len(read_jsonl(log)) >= 1
    assert not (out / "cells" / "seed=3.jsonl").exists() and not (out / "seed-4").exists()


@pytest.mark.slow
def test_a_sweep_stopped_in_a_seed_or_between_seeds_goes_on_to_the_files_of_one_never_stopped(
        reference_data, cache_dir, tmp_path):
    from ditaeval.agents.checkpoints import read_checkpoint
    from ditaeval.train.seed_sweep import seed_sweep

    base = _options(reference_data, cache_dir, tmp_path / "unused")

    def sweep(out: Path, stop_requested=None):
        return seed_sweep(base, [3, 4], out, lambda seed, folder: f"test --seed {seed}", stop_requested=stop_requested)

    def updates_logged(out: Path) -> int:
        log = out / "seed-3" / "logs" / "train.jsonl"
        return len(read_jsonl(log)) if log.is_file() else 0

    out = tmp_path / "stopped"
    with pytest.raises(Stopped, match=r"^seed 3 stopped by SIGTERM at \d+ episodes \(update 2\); what is trained "
                                      r"is saved: rerun the same command to go on$"):
        sweep(out, lambda: "SIGTERM" if updates_logged(out) >= 2 else None)
    # Asked once seed 3 has finished: seed 4 does not start.
    with pytest.raises(Stopped, match=r"^stopped by SIGTERM before seed 4; "):
        sweep(out, lambda: "SIGTERM" if (out / "seed-3" / "training.json").is_file() else None)
    assert (out / "cells" / "seed=3.jsonl").is_file() and not (out / "seed-4").exists()
    sweep(out)
    straight = tmp_path / "straight"
    sweep(straight)
    for seed in (3, 4):
        assert training_files(out / f"seed-{seed}") == training_files(straight / f"seed-{seed}"), seed
    assert (out / "train_sweep.csv").read_bytes() == (straight / "train_sweep.csv").read_bytes()
    assert read_checkpoint(out / "seed-3" / "policy.safetensors")[1]["tensors_sha256"] != read_checkpoint(
        out / "seed-4" / "policy.safetensors")[1]["tensors_sha256"]
