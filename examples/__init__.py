"""Worked examples of ditaeval's plug-in points (docs/PLUGINS.md); each folder's README shows
its command and what it printed. Importable from the repository root (``examples.``)."""
