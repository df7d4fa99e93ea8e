"""``ditaeval.gym``: gymnasium environments over the built-in world and ``--data-dir`` data
(the optional extra ``pip install -e ".[gym]"``; docs/PLUGINS.md).

``NavigationEnv`` (a ``gymnasium.Env``) and ``NavigationVectorEnv`` (a
``gymnasium.vector.VectorEnv``) step the episodes of ``ditaeval run`` (``env.py``). Importing
this package registers them as ``ditaeval/ObjectNav-v0``: ``gymnasium.make(ENV_ID, data_dir=...)``,
``gymnasium.make_vec(ENV_ID, num_envs, vectorization_mode="vector_entry_point", ...)``.
"""

from __future__ import annotations

from ditaeval.gym.env import ENV_ID, INFO_KEYS, Navigation, NavigationEnv, NavigationVectorEnv, observation_space

__all__ = ["ENV_ID", "INFO_KEYS", "Navigation", "NavigationEnv", "NavigationVectorEnv", "observation_space"]
