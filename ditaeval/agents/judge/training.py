"""The judge's supervision from the policy's own rollouts (paper section 3, Appendix A).

A sample is an *effective state* where the policy chose Done: the target is detected in
the state. Its label comes from that step's reward: reward >= 4.0 means the Done
succeeded, label 0 ("stop", the judge's output index 0); otherwise label 1 ("go on").
Samples fill a batch buffer of 64; each full buffer is one focal-loss update (Adam 1e-4),
then the buffer empties. The judge never acts during training.
"""

from __future__ import annotations

import numpy as np
import torch

from ditaeval.agents.checkpoints import non_finite_tensor
from ditaeval.agents.judge.network import focal_loss
from ditaeval.errors import DitaevalError

STOP, GO_ON = 0, 1


def judge_labels(rewards: np.ndarray, positive_reward: float = 4.0) -> np.ndarray:
    """int64 [B]: 0 (stop) where the step's reward >= ``positive_reward``, else 1 (go on)."""
    return np.where(np.asarray(rewards) >= positive_reward, STOP, GO_ON).astype(np.int64)


def effective_done(actions: np.ndarray, target_detected: np.ndarray) -> np.ndarray:
    """bool [B]: the policy chose Done in a state where the target is detected."""
    from ditaeval.world.scene import DONE

    return (np.asarray(actions) == DONE) & np.asarray(target_detected, dtype=bool)


class JudgeBuffer:
    """A batch buffer of ``capacity`` (input, label) samples.

    ``add`` returns the full batches it completed (in arrival order), each
    (inputs float32 [capacity, D], labels int64 [capacity]); the rest stays buffered.
    """

    def __init__(self, capacity: int, input_dim: int):
        self.capacity = int(capacity)
        self.inputs = np.empty((0, input_dim), dtype=np.float32)
        self.labels = np.empty(0, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.labels)

    def add(self, inputs: np.ndarray, labels: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        self.inputs = np.concatenate([self.inputs, np.asarray(inputs, dtype=np.float32)])
        self.labels = np.concatenate([self.labels, np.asarray(labels, dtype=np.int64)])
        batches = []
        while len(self.labels) >= self.capacity:
            batches.append((self.inputs[:self.capacity], self.labels[:self.capacity]))
            self.inputs, self.labels = self.inputs[self.capacity:], self.labels[self.capacity:]
        return batches

    def state(self) -> dict:
        return {"inputs": torch.from_numpy(self.inputs.copy()),
                "labels": torch.from_numpy(self.labels.copy())}

    def load_state(self, state: dict) -> None:
        self.inputs = state["inputs"].numpy().astype(np.float32)
        self.labels = state["labels"].numpy().astype(np.int64)


def classification_metrics(predicted: np.ndarray, labels: np.ndarray) -> dict[str, float | None]:
    """Accuracy and per-class precision / recall (None where undefined: nothing to divide)."""
    predicted = np.asarray(predicted)
    labels = np.asarray(labels)
    out: dict[str, float | None] = {"accuracy": float((predicted == labels).mean())}
    for name, klass in (("stop", STOP), ("go", GO_ON)):
        chosen = predicted == klass
        actual = labels == klass
        hits = float((chosen & actual).sum())
        out[f"precision_{name}"] = hits / chosen.sum() if chosen.any() else None
        out[f"recall_{name}"] = hits / actual.sum() if actual.any() else None
    return out


def stop_if_non_finite(values: dict[str, torch.Tensor], what: str) -> None:
    """Stop a training at the first NaN or infinity: a one-line ``DitaevalError`` naming
    the first non-finite entry of ``values`` (``what``: e.g. "the judge's weight").

    Checked on the losses before each optimizer step and on the weights after it, so
    nothing non-finite is ever saved; what was saved before stays the last good state.
    """
    name = non_finite_tensor(values)
    if name is not None:
        raise DitaevalError(f"training stopped: {what} {name} is NaN or infinite (the training "
                            f"diverged: lower the learning rate or the focal gamma); the files "
                            f"saved before, at the last validation, are kept")


def judge_update(judge: torch.nn.Module, optimizer: torch.optim.Optimizer, inputs: np.ndarray,
                 labels: np.ndarray, gamma: float, device: torch.device | str = "cpu") -> dict:
    """One focal-loss step on one full buffer. Metrics are of the predictions before it."""
    judge.train()
    x = torch.from_numpy(np.ascontiguousarray(inputs)).to(device)
    y = torch.from_numpy(np.ascontiguousarray(labels)).to(device)
    probs = judge(x)
    loss = focal_loss(probs, y, gamma)
    stop_if_non_finite({"focal_loss": loss.detach()}, "the judge's")
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    stop_if_non_finite(dict(judge.named_parameters()), "the judge's weight")
    predicted = probs.detach().argmax(dim=1).cpu().numpy()
    metrics = classification_metrics(predicted, labels)
    metrics.update(loss=float(loss.detach()), samples=int(len(labels)),
                   positives=int((np.asarray(labels) == STOP).sum()))
    return metrics
