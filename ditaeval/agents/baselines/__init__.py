"""The paper's Table 1 baselines that read the frame map (TD-VN, Scene Prior, SAVN,
MJOLNIR-r): their networks, their agent and their checkpoint format.
"""

# The agent names of the family (the registry lists them; torch-free on purpose).
BASELINE_AGENTS = ("tdvn", "scene-prior", "savn", "mjolnir-r")
