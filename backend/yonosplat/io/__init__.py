"""File formats (numpy only: importable without torch, e.g. from Blender)."""
