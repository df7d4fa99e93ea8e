"""MJOLNIR-o, the paper's navigation policy: its network, the observation encoding it reads,
the relation prior, the class embeddings, its agents and its checkpoint format.
"""
