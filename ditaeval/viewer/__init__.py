"""The 3D episode viewer (``ditaeval view episode ID``), built on viser.

- ``episode``: episode tracks, S/E/R markers, shortest paths (no viser; runs are read by
  ``ditaeval.evaluate.run_folder``);
- ``draw``: the scene and the episode as viser scene nodes;
- ``frames``: the egocentric frame with its detected boxes (built-in world);
- ``app``: the server, its GUI and playback, and the standalone HTML export;
- ``browser``: headless Chromium helpers (tests, README screenshot);
- ``commands``: the ``ditaeval view`` command group.
"""
