"""Agents: observation encoding, networks, the judge, action control, checkpoints."""
