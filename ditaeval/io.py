"""Atomic file writes and content hashes.

Every file ditaeval writes goes through these helpers, so an interrupted command
never leaves a half-written file behind: data goes to a temporary file in the same
folder, is flushed to disk, then renamed over the destination.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual permissions
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def dumps_json(obj: Any) -> str:
    """Canonical JSON: sorted keys, 2-space indent, trailing newline (byte-stable)."""
    return json.dumps(obj, sort_keys=True, indent=2, ensure_ascii=False) + "\n"


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_text(path, dumps_json(obj))


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def append_line(path: str | os.PathLike, line: str) -> None:
    """Append one complete line and fsync, so a kill leaves whole lines only.

    Readers of append-only logs must drop a trailing partial line (see ``read_jsonl``).
    """
    with open(path, "a", encoding="utf-8") as handle:
        handle.write(line.rstrip("\n") + "\n")
        handle.flush()
        os.fsync(handle.fileno())


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """Read a JSON-lines file, ignoring a trailing line cut off by an interruption."""
    records = []
    with open(path, encoding="utf-8") as handle:
        lines = handle.read().split("\n")
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            if number == len(lines):  # the last, unterminated line of an interrupted write
                break
            from ditaeval.errors import DitaevalError

            raise DitaevalError(f"{path}: line {number} is not valid JSON; the file is corrupt") from None
    return records


LOCK_FILE = ".ditaeval.lock"


@contextlib.contextmanager
def exclusive_folder(folder: str | os.PathLike, what: str) -> Iterator[Path]:
    """Hold ``folder`` (made if missing) as its one writer while the block runs.

    An exclusive ``fcntl.flock`` on ``folder/.ditaeval.lock``: the OS releases it when the
    process ends, however it ends, so a killed writer never leaves the folder locked. A
    second writer is refused with a one-line ``DitaevalError`` (``what`` names the folder's
    kind, e.g. "run"). A lock file (and a folder) made here is removed again when the block
    fails, so a refused command leaves nothing behind.
    """
    from ditaeval.errors import DitaevalError

    folder = Path(folder)
    made_folder = not folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    lock = folder / LOCK_FILE
    made_lock = not lock.exists()
    handle = open(lock, "a")  # noqa: SIM115 - held open for the block
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.close()
        raise DitaevalError(f"{folder}: another ditaeval process is writing this {what} now; wait "
                            f"for it to end, or use another --out") from None
    try:
        yield folder
    except BaseException:
        if made_lock:
            lock.unlink(missing_ok=True)
        if made_folder and not any(folder.iterdir()):
            folder.rmdir()
        raise
    finally:
        handle.close()


def portable_path(path: str | os.PathLike) -> str:
    """``path`` as a record should hold it: relative to the working folder when it lies
    inside it (a manifest or a checkpoint then names no machine's absolute path), else as
    given."""
    path = Path(path)
    if path.is_absolute():
        with contextlib.suppress(ValueError):
            return path.relative_to(Path.cwd()).as_posix()
    return path.as_posix()


# Files that mark a folder as a command's own (a run, a training, a sweep or an ablation):
# another command's --out may not write into it.
RUN, TRAINING, SWEEP = "run", "training", "sweep or ablation"
OWNED_FOLDER_MARKERS = {"manifest.json": RUN, "episodes.jsonl": RUN, "training.json": TRAINING,
                        "resume.pt": TRAINING, "sweep.json": SWEEP}


def check_output_file(path: str | os.PathLike, flag: str = "--out") -> Path:
    """``path`` if a command may write its file there, else a one-line error: what is at the
    path must be a regular file or nothing (``os.replace`` would turn a device, a FIFO or a
    link into a regular file, and a folder cannot be replaced), and its folder must not be a
    run, training, sweep or ablation folder (the file would mix with, or replace, its own)."""
    from ditaeval.errors import DitaevalError

    path = Path(path)
    if path.is_symlink() or (path.exists() and not path.is_file()):
        kind = ("a link" if path.is_symlink() else "a folder" if path.is_dir()
                else "a device, FIFO or socket")
        raise DitaevalError(f"{flag} {path}: is {kind}, not a file; give the path of a file to write")
    for marker, kind in OWNED_FOLDER_MARKERS.items():
        if (path.parent / marker).is_file():
            raise DitaevalError(f"{flag} {path}: {path.parent} is a {kind} folder ({marker}); write the file "
                                f"elsewhere, so nothing of the {kind} is replaced")
    return path


def check_output_folder(path: str | os.PathLike, kind: str, flag: str = "--out") -> Path:
    """``path`` if a command that writes a folder of ``kind`` (``RUN``, ``TRAINING``,
    ``SWEEP``) may write there, else a one-line error: the path must be a folder or nothing,
    and not another kind's folder (a run written into a training folder would mix their
    files; its checks would find nothing of its own kind there to refuse)."""
    from ditaeval.errors import DitaevalError

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise DitaevalError(f"{flag} {path}: is a file, not a folder; give the folder to write the {kind} in")
    for marker, owner in OWNED_FOLDER_MARKERS.items():
        if owner != kind and (path / marker).is_file():
            raise DitaevalError(f"{flag} {path}: is a {owner} folder ({marker}), not a {kind} folder; choose "
                                f"another {flag} for the {kind}")
    return path
