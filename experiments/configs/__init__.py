"""Config dicts of the entry points in ``experiments/`` (one module per entry point)."""
