"""Scenes, their offline data, the built-in world, and episodes."""
