"""A stop rule: ``ditaeval ablate judge --arm box-size=examples.stop_rule.rule:make_rule``.

p_d grows with the target's box: 0 for a speck, 1 once the box covers ``FULL_AREA`` of the
frame; eq. 2 then stops (p_d + p_lambda >= threshold) or samples as for every arm.
"""

from __future__ import annotations

import numpy as np

from ditaeval.agents.judge.stop_rule_plugins import StopInputs

FULL_AREA = 0.02  # box area / 300^2 at which p_d reaches 1


class BoxSizeRule:
    """The StopRule protocol (ditaeval.agents.judge.stop_rule_plugins): name, p_stop."""

    name = "box-size"

    def p_stop(self, inputs: StopInputs) -> np.ndarray:
        """p_d float64 [K] in [0, 1] at the K rows where the target is detected."""
        return np.clip(inputs.box_area.astype(np.float64) / FULL_AREA, 0.0, 1.0)


def make_rule() -> BoxSizeRule:
    """The plug-in factory, called with no arguments."""
    return BoxSizeRule()
