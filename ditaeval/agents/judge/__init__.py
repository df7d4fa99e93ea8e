"""The judge and eq. 2: the judge network and the focal loss, the stop rules (the trained
judge, the gate, the box rule, the oracle), the action control that fuses them with the
policy, the judge's training step, plug-in stop rules, DITA's agent and the judge's
checkpoint format.
"""
