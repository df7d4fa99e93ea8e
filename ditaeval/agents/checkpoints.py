"""Checkpoints: one safetensors file per network, with JSON metadata in its header.

The container every family's checkpoint format is written in (``mjolnir/checkpoint.py``,
``judge/checkpoint.py``, ``baselines/checkpoint.py``, ``servo/checkpoint.py``). The
header's ``__metadata__["ditaeval"]`` holds canonical JSON:

```
{"format": "ditaeval-checkpoint", "format_version": 1,
 "kind": "policy" | "judge" | "baseline" | "servo",
 "network": "mjolnir-o" | "judge" | "tdvn" | "scene-prior" | "savn" | "mjolnir-r" | "servo",
 "config": {...},                      # the network's config fields
 "classes": {"count": 101, "sha256": ...}, "embedding_sha256": ...,
 "box_rule": "largest" | "mean",
 "training": {...}, "steps": {...}, "validation": {...},   # given by the caller
 "ditaeval_version": "0.1.0",
 "tensors_sha256": ...,                # names, dtypes, shapes and bytes of every tensor
 "metadata_sha256": ...}               # the JSON above without this field
```

The small interface a family writes its format with: ``write_checkpoint(path, tensors,
header)`` (refusing non-finite tensors; ``caller_sections(metadata)`` starts the header) and
``read_checkpoint(path)`` (the format and both checksums), then the checks its loader
shares: ``expect_kind``, ``expect_classes``, ``load_state`` (the state dict's names and
shapes), ``require_tensors``. Also ``inspect_checkpoint`` and reading an original
torch-saved ``.dat`` state dict safely (``read_original_state_dict``). Each loader raises a
one-line ``DitaevalError`` on any mismatch.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import warnings
import zipfile
from pathlib import Path

import torch

import ditaeval
from ditaeval.errors import DitaevalError
from ditaeval.io import atomic_write_bytes, dumps_json

FORMAT = "ditaeval-checkpoint"


FORMAT_VERSION = 1


HEADER_KEY = "ditaeval"


def tensors_sha256(tensors: dict[str, torch.Tensor]) -> str:
    """sha256 over every tensor's name, dtype, shape and bytes, in name order."""
    digest = hashlib.sha256()
    for name in sorted(tensors):
        tensor = tensors[name].detach().cpu().contiguous()
        digest.update(f"{name}|{tensor.dtype}|{tuple(tensor.shape)}\n".encode())
        digest.update(tensor.view(torch.uint8).numpy().tobytes() if tensor.numel() else b"")
    return digest.hexdigest()


def non_finite_tensor(tensors: dict[str, torch.Tensor]) -> str | None:
    """The first (by name) floating-point tensor holding a NaN or an infinity, or None.

    A NaN or an infinity makes the tensor's sum non-finite: one pass without a mask (about
    20 times cheaper than ``isfinite``, so the trainer can check every update); a sum that
    overflowed is told apart by the exact check."""
    for name in sorted(tensors):
        tensor = tensors[name].detach()
        if (tensor.is_floating_point() and not math.isfinite(float(tensor.sum()))
                and not bool(torch.isfinite(tensor).all())):
            return name
    return None


def _refuse_non_finite(path, tensors: dict[str, torch.Tensor], doing: str) -> None:
    name = non_finite_tensor(tensors)
    if name is not None:
        raise DitaevalError(f"{path}: tensor {name} holds NaN or infinite values ({doing}); the "
                            f"network is broken, e.g. by a training that diverged")


def _metadata_sha256(metadata: dict) -> str:
    body = {key: value for key, value in metadata.items() if key != "metadata_sha256"}
    return hashlib.sha256(dumps_json(body).encode()).hexdigest()


def write_checkpoint(path: str | Path, tensors: dict[str, torch.Tensor], metadata: dict) -> dict:
    from safetensors.torch import save

    tensors = {name: t.detach().cpu().contiguous().clone() for name, t in tensors.items()}
    _refuse_non_finite(path, tensors, "not written")
    metadata = dict(metadata, format=FORMAT, format_version=FORMAT_VERSION,
                    ditaeval_version=ditaeval.__version__,
                    tensors_sha256=tensors_sha256(tensors))
    metadata["metadata_sha256"] = _metadata_sha256(metadata)
    json.loads(json.dumps(metadata))  # fail here, not at load time, on non-JSON values
    atomic_write_bytes(path, save(tensors, metadata={HEADER_KEY: dumps_json(metadata)}))
    return metadata


def caller_sections(metadata: dict | None) -> dict:
    metadata = dict(metadata or {})
    reserved = {"format", "format_version", "kind", "network", "config", "classes",
                "embedding_sha256", "box_rule", "relation_prior", "ditaeval_version",
                "tensors_sha256", "metadata_sha256"}
    clash = sorted(reserved & set(metadata))
    if clash:
        raise DitaevalError(f"checkpoint metadata key {clash[0]!r} is set by ditaeval itself")
    return metadata


def read_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], dict]:
    """Tensors and verified metadata of any ditaeval checkpoint (no kind check)."""
    from safetensors import SafetensorError
    from safetensors.torch import load

    path = Path(path)
    if not path.is_file():
        raise DitaevalError(f"{path}: no such checkpoint file")
    data = path.read_bytes()
    try:
        tensors = load(data)
        header_length = int.from_bytes(data[:8], "little")
        header = json.loads(data[8:8 + header_length])
    except (SafetensorError, ValueError, UnicodeDecodeError) as err:
        raise DitaevalError(f"{path}: truncated or not a safetensors checkpoint "
                            f"({str(err).splitlines()[0][:100]}); re-save or re-download it") from None
    try:
        metadata = json.loads((header.get("__metadata__") or {})[HEADER_KEY])
    except (KeyError, TypeError, json.JSONDecodeError):
        raise DitaevalError(f"{path}: unknown format: a safetensors file without ditaeval metadata; "
                            f"import original weights with `ditaeval checkpoints import`") from None
    if not isinstance(metadata, dict) or metadata.get("format") != FORMAT:
        raise DitaevalError(f"{path}: unknown format {metadata.get('format')!r}; "
                            f"expected a {FORMAT} file")
    if metadata.get("format_version") != FORMAT_VERSION:
        raise DitaevalError(f"{path}: checkpoint format version {metadata.get('format_version')} is not "
                            f"supported by this ditaeval (reads version {FORMAT_VERSION})")
    if metadata.get("metadata_sha256") != _metadata_sha256(metadata):
        raise DitaevalError(f"{path}: corrupt checkpoint: its metadata does not match its checksum")
    if metadata.get("tensors_sha256") != tensors_sha256(tensors):
        raise DitaevalError(f"{path}: corrupt checkpoint: tensor data does not match its checksum")
    _refuse_non_finite(path, tensors, "refused")
    return tensors, metadata


def expect_kind(path, metadata: dict, kind: str) -> None:
    if metadata.get("kind") != kind:
        raise DitaevalError(f"{path}: is a {metadata.get('kind')} checkpoint, expected a {kind} "
                            f"checkpoint")


def expect_classes(path, metadata: dict, num_classes: int) -> None:
    count = metadata.get("classes", {}).get("count")
    if count != num_classes:
        raise DitaevalError(f"{path}: made for {count} object classes, this world has {num_classes}")


def load_state(path, module: torch.nn.Module, tensors: dict[str, torch.Tensor]) -> None:
    expected = module.state_dict()
    state = {name: tensors[name] for name in expected if name in tensors}
    missing = sorted(set(expected) - set(state))
    wrong = [name for name in state if state[name].shape != expected[name].shape]
    if missing or wrong:
        what = f"tensor {missing[0]} missing" if missing else f"tensor {wrong[0]} has the wrong shape"
        raise DitaevalError(f"{path}: {what} for its network config; the checkpoint is damaged")
    module.load_state_dict(state)


def inspect_checkpoint(path: str | Path) -> dict:
    """The verified metadata plus a tensor summary (name -> [dtype, shape])."""
    tensors, metadata = read_checkpoint(path)
    summary = {name: [str(t.dtype).removeprefix("torch."), list(t.shape)]
               for name, t in sorted(tensors.items())}
    return dict(metadata, tensors=summary, path=str(path))


def read_original_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """A torch-saved state dict, loaded with ``weights_only=True`` (no pickle code runs);
    anything but a flat mapping of names to tensors is refused."""
    path = Path(path)
    if not path.is_file():
        raise DitaevalError(f"{path}: no such file")
    _check_zip_crcs(path)
    try:
        with warnings.catch_warnings():  # torch warns about pickle protocols; the error says it all
            warnings.simplefilter("ignore")
            loaded = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - whatever the unpickler trips on, the file is refused
        found = (re.search(r"WeightsUnpickler error:\s*(.+?)(?: was not an allowed global|\n|$)",
                           str(err)) or re.search(r"(Trying to load unsupported GLOBAL \S+)", str(err)))
        reason = found.group(1).strip() if found else type(err).__name__
        raise DitaevalError(f"{path}: refused: not a plain torch state dict of tensors (loading it "
                            f"would run pickled code, or the file is damaged: {reason[:100]})") from None
    if not isinstance(loaded, dict) or not all(
            isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in loaded.items()):
        raise DitaevalError(f"{path}: refused: holds a {type(loaded).__name__} that is not a flat "
                            f"dict of named tensors")
    _refuse_non_finite(path, loaded, "refused")
    return dict(loaded)


def _check_zip_crcs(path: Path) -> None:
    """A torch file of the zip format (torch >= 1.6) must pass its members' CRC checks:
    ``torch.load`` does not verify them, so a damaged file would load changed weights."""
    if not zipfile.is_zipfile(path):
        return  # the legacy format has no checksums
    try:
        with zipfile.ZipFile(path) as archive:
            damaged = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError) as err:
        raise DitaevalError(f"{path}: refused: a damaged zip archive ({err}); download it again") from None
    if damaged is not None:
        raise DitaevalError(f"{path}: refused: member {damaged} fails its zip CRC check (the file is "
                            f"damaged); download it again")


def require_tensors(path, state: dict, names) -> None:
    missing = [name for name in names if name not in state]
    if missing:
        raise DitaevalError(f"{path}: no tensor {missing[0]!r}: not an original "
                            f"{'judge' if 'expand1.weight' in names else 'MJOLNIR-o'} state dict")
