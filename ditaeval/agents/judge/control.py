"""DITA's action control (paper eq. 2), batched, with the fusion threshold as a parameter.

With p_lambda = P_con(Done) (the policy) and p_d = the judge's P(stop), per row:

1. target detected and p_d + p_lambda >= threshold: Done                  ("fused")
2. target detected and the judge says "stop": sample P_con              ("judge_stop")
3. target detected otherwise (the judge says "go on"): sample P_sub       ("judge_go")
4. target not detected (the judge is not consulted): sample P_sub         ("undetected")

The judge's stop / go-on decision is drawn (``judge_draw="sample"``, the default and the
paper: stop iff u0 < p_d) or taken by argmax (``"argmax"``: stop iff p_d >= 0.5, as the
original code evaluates). Every judge variant (learned, gate, box, oracle:
``agents/judge/stop_rules.py``) only changes p_d; this rule is written once, here.

P_sub is P_con without Done, renormalised. Sampling it directly with its own draw (u2)
replaces the original's loop that resampled P_con up to 51 times until the sample was
not Done: the same distribution, without the (rare) fall-through to Done after 51 tries,
and with a fixed number of draws per step so episodes stay reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ditaeval.agents.base import DECISION_INDEX, sample_categorical, without_done
from ditaeval.world.scene import DONE

DEFAULT_THRESHOLD = 1.5
JUDGE_DRAWS = ("sample", "argmax")
ARGMAX_STOP = 0.5  # argmax of [p_d, 1 - p_d]: stop on p_d >= 0.5


@dataclass
class ControlResult:
    """action int64 [B], decision int8 [B] (index into DECISIONS), policy_action int64 [B]."""

    action: np.ndarray
    decision: np.ndarray
    policy_action: np.ndarray


def fused_control(p_con: np.ndarray, p_d: np.ndarray, detected: np.ndarray, uniforms: np.ndarray,
                  threshold: float = DEFAULT_THRESHOLD, judge_draw: str = "sample") -> ControlResult:
    """Paper eq. 2 for B rows.

    p_con: float [B, 6] policy probabilities; p_d: float [B] judge P(stop) (ignored, may be
    NaN, where not detected); detected: bool [B] target detected; uniforms: float [B, 3]
    (u0 judge sample, u1 P_con sample, u2 P_sub sample); judge_draw: ``sample`` (u0 < p_d)
    or ``argmax`` (p_d >= 0.5; u0 is then unused).
    """
    if judge_draw not in JUDGE_DRAWS:
        raise ValueError(f"judge_draw must be one of {JUDGE_DRAWS}, got {judge_draw!r}")
    p_con = np.asarray(p_con, dtype=np.float64)
    detected = np.asarray(detected, dtype=bool)
    p_d = np.where(detected, np.asarray(p_d, dtype=np.float64), 0.0)
    policy_action = sample_categorical(p_con, uniforms[:, 1])
    sub_action = sample_categorical(without_done(p_con), uniforms[:, 2])
    fused = detected & (p_d + p_con[:, DONE] >= threshold)
    says_stop = p_d >= ARGMAX_STOP if judge_draw == "argmax" else uniforms[:, 0] < p_d
    judge_stop = detected & ~fused & says_stop
    judge_go = detected & ~fused & ~judge_stop
    action = np.where(fused, DONE, np.where(judge_stop, policy_action, sub_action)).astype(np.int64)
    decision = np.full(len(action), DECISION_INDEX["undetected"], dtype=np.int8)
    decision[fused] = DECISION_INDEX["fused"]
    decision[judge_stop] = DECISION_INDEX["judge_stop"]
    decision[judge_go] = DECISION_INDEX["judge_go"]
    return ControlResult(action=action, decision=decision, policy_action=policy_action)
