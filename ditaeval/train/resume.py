"""The training state file (``resume.pt``): written at every validation, between them every
``--save-every`` seconds and on a stop request (``stopping.py``), read by ``--resume``.

A header, the sha256 of the ``torch.save`` bytes, then those bytes: ``torch.load`` would
happily load a file with a flipped byte in a tensor, so the checksum is checked first and
the payload is read with ``weights_only=True`` (no pickle code runs).
"""

from __future__ import annotations

import hashlib
import io
from pathlib import Path

import torch

from ditaeval.errors import DitaevalError
from ditaeval.io import atomic_write_bytes

RESUME_FILE = "resume.pt"
RESUME_MAGIC = b"ditaeval-resume-1\n"


def save_resume(path: Path, payload: dict) -> None:
    """Write ``payload`` (tensors, strings, numbers; nested dicts) atomically."""
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    data = buffer.getvalue()
    atomic_write_bytes(path, RESUME_MAGIC + hashlib.sha256(data).hexdigest().encode() + b"\n" + data)


def load_resume(path: Path) -> dict:
    """The payload of ``save_resume``; a damaged or foreign file is a one-line error."""
    raw = path.read_bytes()
    digest, data = raw[len(RESUME_MAGIC):len(RESUME_MAGIC) + 64], raw[len(RESUME_MAGIC) + 65:]
    if not raw.startswith(RESUME_MAGIC) or hashlib.sha256(data).hexdigest().encode() != digest:
        raise DitaevalError(f"{path}: the training state is damaged or not ditaeval's (checksum "
                            f"mismatch); start again without --resume in a new --out folder")
    try:
        return torch.load(io.BytesIO(data), weights_only=True, map_location="cpu")  # any device resumes it
    except Exception as err:  # a foreign payload with a valid header
        raise DitaevalError(f"{path}: cannot read the training state ({type(err).__name__}); "
                            f"start again without --resume in a new --out folder") from None
