"""Checks shared by the command-line tests (importable: pytest puts ``tests/`` on the path)."""

from __future__ import annotations


def one_line_error(result, *fragments) -> str:
    """The error line of a refused command (exit 2, one line on stderr, no traceback), which
    must hold every fragment."""
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert "Traceback" not in result.output
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


def processes_with(environment_entry: str) -> list[int]:
    """Pids of the live processes whose environment holds ``environment_entry`` (Linux's /proc)."""
    from pathlib import Path

    found = []
    for folder in Path("/proc").iterdir():
        try:
            if folder.name.isdigit() and environment_entry.encode() in (folder / "environ").read_bytes().split(b"\0"):
                found.append(int(folder.name))
        except OSError:  # gone meanwhile, or not ours
            continue
    return found


def training_files(out) -> dict[str, bytes]:
    """The checkpoints and logs of a finished training (bytes): what a rerun, or a run stopped
    and resumed, must equal. The judge's when the training has one."""
    names = ["policy.safetensors", "logs/train.jsonl", "logs/val.jsonl", "logs/train.csv"]
    if (out / "judge.safetensors").is_file():
        names += ["judge.safetensors", "logs/judge.jsonl", "logs/judge.csv"]
    return {name: (out / name).read_bytes() for name in names}
