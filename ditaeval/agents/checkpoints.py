"""Checkpoints: one safetensors file per network, with JSON metadata in its header.

The header's ``__metadata__["ditaeval"]`` holds canonical JSON:

```
{"format": "ditaeval-checkpoint", "format_version": 1,
 "kind": "policy" | "judge" | "baseline" | "servo",
 "network": "mjolnir-o" | "judge" | "tdvn" | "scene-prior" | "savn" | "mjolnir-r" | "servo",
 "config": {...},                      # MjolnirConfig / JudgeConfig fields
 "classes": {"count": 101, "sha256": ...}, "embedding_sha256": ...,
 "box_rule": "largest" | "mean",
 "relation_prior": {...},              # policy: RelationPrior.to_metadata()
 "training": {...}, "steps": {...}, "validation": {...},   # given by the caller
 "ditaeval_version": "0.1.0",
 "tensors_sha256": ...,                # names, dtypes, shapes and bytes of every tensor
 "metadata_sha256": ...}               # the JSON above without this field
```

Tensors: the network's ``state_dict`` (our names), plus ``relation_prior.adjacency``
(the binary adjacency the policy was initialised from) for a policy. Loading checks the
format, both checksums, the kind, the class count and (judge) the frame width, and
raises a one-line ``DitaevalError`` on any mismatch. The baselines' files are written and
read by ``baseline_checkpoints.py``.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import warnings
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

import ditaeval
from ditaeval.agents.embeddings import class_list_hash, embedding_hash
from ditaeval.agents.encoding import BOX_RULES
from ditaeval.agents.networks import Judge, JudgeConfig, MjolnirConfig, MjolnirO
from ditaeval.agents.relations import RelationPrior
from ditaeval.agents.servo import ServoConfig
from ditaeval.agents.stop_rules import BoxCalibration
from ditaeval.errors import DitaevalError
from ditaeval.io import atomic_write_bytes, dumps_json, sha256_file
from ditaeval.world.classes import NUM_CLASSES

FORMAT = "ditaeval-checkpoint"
FORMAT_VERSION = 1
HEADER_KEY = "ditaeval"
ADJACENCY_TENSOR = "relation_prior.adjacency"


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


def _save(path: str | Path, tensors: dict[str, torch.Tensor], metadata: dict) -> dict:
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


def _caller_sections(metadata: dict | None) -> dict:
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


def _expect_kind(path, metadata: dict, kind: str) -> None:
    if metadata.get("kind") != kind:
        raise DitaevalError(f"{path}: is a {metadata.get('kind')} checkpoint, expected a {kind} "
                            f"checkpoint")


def _expect_classes(path, metadata: dict, num_classes: int) -> None:
    count = metadata.get("classes", {}).get("count")
    if count != num_classes:
        raise DitaevalError(f"{path}: made for {count} object classes, this world has {num_classes}")


def _load_state(path, module: torch.nn.Module, tensors: dict[str, torch.Tensor]) -> None:
    expected = module.state_dict()
    state = {name: tensors[name] for name in expected if name in tensors}
    missing = sorted(set(expected) - set(state))
    wrong = [name for name in state if state[name].shape != expected[name].shape]
    if missing or wrong:
        what = f"tensor {missing[0]} missing" if missing else f"tensor {wrong[0]} has the wrong shape"
        raise DitaevalError(f"{path}: {what} for its network config; the checkpoint is damaged")
    module.load_state_dict(state)


# -- policy ------------------------------------------------------------------------------------
@dataclass
class PolicyCheckpoint:
    """A loaded policy: the network (eval mode), its metadata, prior and box rule."""

    model: MjolnirO
    metadata: dict
    prior: RelationPrior

    @property
    def box_rule(self) -> str:
        return self.metadata["box_rule"]

    @property
    def embeddings(self) -> np.ndarray:
        return self.model.all_glove.cpu().numpy().copy()


def save_policy(path: str | Path, model: MjolnirO, box_rule: str, prior: RelationPrior,
                metadata: dict | None = None) -> dict:
    """Write a policy checkpoint; ``metadata``: training config, step counts, validation
    metrics (any JSON-ready dict, keys other than the reserved ones). Returns the header."""
    if box_rule not in BOX_RULES:
        raise DitaevalError(f"unknown box rule {box_rule!r}: use one of {', '.join(BOX_RULES)}")
    embeddings = model.all_glove.detach().cpu().numpy()
    header = _caller_sections(metadata)
    header.update(kind="policy", network="mjolnir-o", config=model.config.to_dict(),
                  classes={"count": model.config.num_classes, "sha256": class_list_hash()},
                  embedding_sha256=embedding_hash(embeddings), box_rule=box_rule,
                  relation_prior=prior.to_metadata())
    tensors = dict(model.state_dict())
    tensors[ADJACENCY_TENSOR] = torch.as_tensor(np.asarray(prior.adjacency, dtype=np.float32))
    return _save(path, tensors, header)


def load_policy(path: str | Path, num_classes: int = NUM_CLASSES) -> PolicyCheckpoint:
    """Read and check a policy checkpoint."""
    tensors, metadata = read_checkpoint(path)
    _expect_kind(path, metadata, "policy")
    _expect_classes(path, metadata, num_classes)
    config = MjolnirConfig.from_dict(metadata["config"])
    embeddings = tensors.get("all_glove")
    adjacency = tensors.get(ADJACENCY_TENSOR)
    if embeddings is None or adjacency is None:
        raise DitaevalError(f"{path}: policy checkpoint lacks its embeddings or adjacency; damaged")
    if embedding_hash(embeddings.numpy()) != metadata.get("embedding_sha256"):
        raise DitaevalError(f"{path}: class embeddings do not match the recorded embedding hash")
    try:
        model = MjolnirO(config, embeddings.numpy(), adjacency.numpy())
    except ValueError as err:
        raise DitaevalError(f"{path}: {err}") from None
    _load_state(path, model, tensors)
    prior = RelationPrior.from_metadata(metadata["relation_prior"], adjacency.numpy())
    return PolicyCheckpoint(model=model.eval(), metadata=metadata, prior=prior)


# -- judge -------------------------------------------------------------------------------------
@dataclass
class JudgeCheckpoint:
    model: Judge
    metadata: dict


def save_judge(path: str | Path, model: Judge, embeddings: np.ndarray, box_rule: str,
               metadata: dict | None = None) -> dict:
    """Write a judge checkpoint. ``embeddings``: the [N, E] class vectors its inputs use."""
    if box_rule not in BOX_RULES:
        raise DitaevalError(f"unknown box rule {box_rule!r}: use one of {', '.join(BOX_RULES)}")
    embeddings = np.asarray(embeddings, dtype=np.float32)
    if embeddings.shape[1] != model.config.embed_dim:
        raise DitaevalError(f"embeddings are {embeddings.shape[1]} wide, the judge expects "
                            f"{model.config.embed_dim}")
    header = _caller_sections(metadata)
    header.update(kind="judge", network="judge", config=model.config.to_dict(),
                  classes={"count": int(embeddings.shape[0]), "sha256": class_list_hash()},
                  embedding_sha256=embedding_hash(embeddings), box_rule=box_rule)
    return _save(path, model.state_dict(), header)


def load_judge(path: str | Path, frame_dim: int | None = None, num_classes: int = NUM_CLASSES,
               embedding_sha256: str | None = None) -> JudgeCheckpoint:
    """Read and check a judge checkpoint; ``frame_dim``: the data's frame feature width."""
    tensors, metadata = read_checkpoint(path)
    _expect_kind(path, metadata, "judge")
    _expect_classes(path, metadata, num_classes)
    config = JudgeConfig.from_dict(metadata["config"])
    if frame_dim is not None and config.frame_dim != frame_dim:
        raise DitaevalError(f"{path}: judge made for {config.frame_dim}-wide frame features, the data "
                            f"has {frame_dim}; train a judge on this data")
    if embedding_sha256 is not None and metadata.get("embedding_sha256") != embedding_sha256:
        raise DitaevalError(f"{path}: judge was trained with other class embeddings than the policy")
    model = Judge(config)
    _load_state(path, model, tensors)
    return JudgeCheckpoint(model=model.eval(), metadata=metadata)


def inspect_checkpoint(path: str | Path) -> dict:
    """The verified metadata plus a tensor summary (name -> [dtype, shape])."""
    tensors, metadata = read_checkpoint(path)
    summary = {name: [str(t.dtype).removeprefix("torch."), list(t.shape)]
               for name, t in sorted(tensors.items())}
    return dict(metadata, tensors=summary, path=str(path))


# -- import of the original .dat weights -------------------------------------------------------
# Original JudgeModelCM names -> ours (each with .weight and .bias).
JUDGE_NAMES = {
    "expand1": "context_branch.0", "expand2": "context_branch.2",
    "suqeeze1": "embedding_branch.0", "suqeeze2": "embedding_branch.2",
    "suqeeze3": "frame_branch.0", "suqeeze4": "frame_branch.2",
    "suqeeze5": "frame_branch.4", "suqeeze6": "frame_branch.6",
    "expand3": "count_branch.0", "finalmapping": "final",
}
# Original MJOLNIR-o names kept as they are (ours were chosen equal); the rest is dropped.
POLICY_NAMES = ("A", "all_glove", "W0.weight", "W1.weight", "W2.weight", "W3.weight",
                "final_mapping.weight", "final_mapping.bias", "embed_action.weight",
                "embed_action.bias", "lstm.weight_ih", "lstm.weight_hh", "lstm.bias_ih",
                "lstm.bias_hh", "actor_linear.weight", "actor_linear.bias",
                "critic_linear.weight", "critic_linear.bias")
POLICY_DROPPED_PREFIXES = ("action_predict_linear.",)
BASELINE_IMPORT_KINDS = ("tdvn", "scene-prior", "savn", "mjolnir-r")  # baseline_checkpoints.py
IMPORT_KINDS = ("mjolnir-o", "judge") + BASELINE_IMPORT_KINDS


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


def _require(path, state: dict, names) -> None:
    missing = [name for name in names if name not in state]
    if missing:
        raise DitaevalError(f"{path}: no tensor {missing[0]!r}: not an original "
                            f"{'judge' if 'expand1.weight' in names else 'MJOLNIR-o'} state dict")


def policy_from_original(state: dict[str, torch.Tensor], path="state dict") -> MjolnirO:
    """An MJOLNIR-o network holding the original weights (sizes read from the shapes)."""
    _require(path, state, POLICY_NAMES)
    unknown = sorted(name for name in state if name not in POLICY_NAMES
                     and not name.startswith(POLICY_DROPPED_PREFIXES))
    if unknown:
        raise DitaevalError(f"{path}: unexpected tensor {unknown[0]!r} for MJOLNIR-o")
    config = MjolnirConfig(num_classes=state["A"].shape[0], embed_dim=state["all_glove"].shape[1],
                           hidden_size=state["lstm.weight_hh"].shape[1],
                           gcn_out=state["final_mapping.weight"].shape[0],
                           gcn_node_out=state["W2.weight"].shape[0],
                           action_embed=state["embed_action.weight"].shape[0],
                           num_actions=state["actor_linear.weight"].shape[0])
    if state["lstm.weight_ih"].shape[1] != config.lstm_input:
        raise DitaevalError(f"{path}: lstm.weight_ih takes {state['lstm.weight_ih'].shape[1]} inputs, "
                            f"the layout gives {config.lstm_input}")
    n = config.num_classes
    try:
        model = MjolnirO(config, state["all_glove"].float().numpy(), np.eye(n, dtype=np.float32))
    except ValueError as err:
        raise DitaevalError(f"{path}: {err}") from None
    _load_state(path, model, {name: state[name].float() for name in POLICY_NAMES})
    return model


def judge_from_original(state: dict[str, torch.Tensor], path="state dict") -> Judge:
    """A judge holding the original JudgeModelCM weights (widths read from the shapes)."""
    names = [f"{old}.{part}" for old in JUDGE_NAMES for part in ("weight", "bias")]
    _require(path, state, names)
    unknown = sorted(set(state) - set(names))
    if unknown:
        raise DitaevalError(f"{path}: unexpected tensor {unknown[0]!r} for the judge")
    config = JudgeConfig(embed_dim=state["suqeeze1.weight"].shape[1],
                         frame_dim=state["suqeeze3.weight"].shape[1],
                         context_width=state["expand1.weight"].shape[1])
    model = Judge(config)
    renamed = {f"{JUDGE_NAMES[old]}.{part}": state[f"{old}.{part}"].float()
               for old in JUDGE_NAMES for part in ("weight", "bias")}
    _load_state(path, model, renamed)
    return model


def import_original(kind: str, source: str | Path, out: str | Path, box_rule: str | None = None,
                    embeddings: np.ndarray | None = None, c2p: dict | None = None) -> dict:
    """Convert an original ``.dat`` (``mjolnir-o``, ``judge`` or a baseline of
    ``BASELINE_IMPORT_KINDS``, see ``baseline_checkpoints.import_baseline``) into a ditaeval
    checkpoint.

    The policy keeps its own embeddings (``all_glove``); its recorded adjacency is the
    non-zero pattern of the imported (normalised, trained) ``A``. A judge records the
    class ``embeddings`` its inputs use (default: the built-in ones). Box rule defaults:
    ``mean`` for MJOLNIR-o (how it was trained), ``largest`` for the judge.
    """
    from ditaeval.agents.embeddings import builtin_embeddings

    if kind not in IMPORT_KINDS:
        raise DitaevalError(f"unknown import kind {kind!r}: use one of {', '.join(IMPORT_KINDS)}")
    if kind in BASELINE_IMPORT_KINDS:
        from ditaeval.agents.baseline_checkpoints import import_baseline

        vectors = builtin_embeddings() if embeddings is None else embeddings
        return import_baseline(kind, source, out, vectors, box_rule=box_rule, c2p=c2p)
    state = read_original_state_dict(source)
    provenance = {"imported_from": {"file": Path(source).name, "sha256": sha256_file(source),
                                    "kind": kind}}
    if kind == "mjolnir-o":
        model = policy_from_original(state, source)
        adjacency = (model.A.detach().numpy() != 0).astype(np.float32)
        prior = RelationPrior(adjacency=adjacency, c2p=c2p or {},
                              source={"kind": "imported", "file": Path(source).name})
        return save_policy(out, model, box_rule or "mean", prior, provenance)
    model = judge_from_original(state, source)
    vectors = builtin_embeddings() if embeddings is None else np.asarray(embeddings, np.float32)
    if vectors.shape[1] != model.config.embed_dim:
        raise DitaevalError(f"{source}: the judge takes {model.config.embed_dim}-wide class embeddings, "
                            f"the given ones are {vectors.shape[1]} wide; pass the GloVe file "
                            f"(--glove thor_glove/glove_thorv1_300.hdf5)")
    return save_judge(out, model, vectors, box_rule or "largest", provenance)



# -- servo: the hand-coded reference's calibrated stop thresholds --------------------------------
@dataclass
class ServoCheckpoint:
    """A loaded servo file: its stop calibration, its constants and its metadata."""

    calibration: BoxCalibration
    config: ServoConfig
    metadata: dict


def save_servo(path: str | Path, calibration: BoxCalibration, config: ServoConfig,
               metadata: dict | None = None) -> dict:
    """Write the servo's stop thresholds. Tensors: ``area_threshold`` float64 [N, H] (0 where
    the cell never stops) and ``stops`` uint8 [N, H]; the metadata keeps the readable
    calibration (per class and horizon: threshold, source, samples)."""
    never = np.isinf(calibration.thresholds)
    tensors = {"area_threshold": torch.from_numpy(np.where(never, 0.0, calibration.thresholds)),
               "stops": torch.from_numpy((~never).astype(np.uint8))}
    header = _caller_sections(metadata)
    header.update(kind="servo", network="servo", config=asdict(config), box_rule=calibration.box_rule,
                  classes={"count": int(calibration.thresholds.shape[0]), "sha256": class_list_hash()},
                  calibration=calibration.to_json())
    return _save(path, tensors, header)


def load_servo(path: str | Path, num_classes: int = NUM_CLASSES) -> ServoCheckpoint:
    tensors, metadata = read_checkpoint(path)
    _expect_kind(path, metadata, "servo")
    _expect_classes(path, metadata, num_classes)
    try:
        calibration = BoxCalibration.from_json(metadata["calibration"])
        config = ServoConfig(**metadata["config"])
        stops = tensors["stops"].numpy().astype(bool)
        thresholds = np.where(stops, tensors["area_threshold"].numpy(), np.inf)
    except (KeyError, TypeError, ValueError):
        raise DitaevalError(f"{path}: servo checkpoint without a readable calibration; make it again "
                            f"with `ditaeval checkpoints calibrate-servo`") from None
    if not np.array_equal(thresholds, calibration.thresholds):
        raise DitaevalError(f"{path}: corrupt servo checkpoint: its thresholds and its calibration differ")
    return ServoCheckpoint(calibration=calibration, config=config, metadata=metadata)
