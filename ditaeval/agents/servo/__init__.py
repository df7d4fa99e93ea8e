"""The hand-coded servo: a reference agent that steers to the target's box, with calibrated
stop thresholds (its checkpoint format).
"""
