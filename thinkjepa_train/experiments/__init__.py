"""Experiments over many runs: grids and their tables, plan's episodes."""
