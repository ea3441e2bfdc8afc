"""Config dicts of ``python -m data_gen`` (``--config demo`` / ``--config paper``).

Keys (defaults and meaning are documented in ``demo.py`` and docs/dataset.md): sim_preset,
episodes_per_scenario, episodes_per_archive, batch_size, seed, compression, compress_level,
validate, sim. ``--set key=value`` overrides are validated by
``chronodreamer_jax.config.apply_overrides`` after the ``sim`` section has been expanded to every
SimConfig field of the preset (so ``--set sim.<unknown>=1`` is an error too).
"""

from __future__ import annotations

import copy

from data_gen.configs import demo, paper

CONFIGS = {"demo": demo.CONFIG, "paper": paper.CONFIG}


def get_config(name: str) -> dict:
    """A deep copy of the named config dict."""
    if name not in CONFIGS:
        raise ValueError(f"unknown data config {name!r}; known: {sorted(CONFIGS)}")
    return copy.deepcopy(CONFIGS[name])
