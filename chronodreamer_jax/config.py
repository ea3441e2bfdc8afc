"""Config dicts with validated ``--set key=value`` overrides, shared by every entry point.

Configs are nested plain dicts of documented defaults (each entry point's ``configs`` module).
Overrides use dotted keys (``train.batch_size=8``); an unknown key is an error, so a typo never
silently trains the wrong model. Values are parsed as Python literals (ints, floats, bools,
tuples, lists, None) and otherwise kept as strings; the parsed value must match the default's
type (an int default accepts only ints, a float default accepts ints and floats).
"""

from __future__ import annotations

import ast
import copy
from typing import Any, Iterable, Mapping


def parse_value(text: str) -> Any:
    """Parses an override's value: a Python literal if it is one, else the plain string."""
    lowered = text.strip()
    if lowered in ("true", "True"):
        return True
    if lowered in ("false", "False"):
        return False
    if lowered in ("none", "None", "null"):
        return None
    try:
        return ast.literal_eval(lowered)
    except (ValueError, SyntaxError):
        return lowered


def _check_type(key: str, default: Any, value: Any) -> Any:
    if default is None or value is None:
        return value
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ValueError(f"override {key}={value!r}: expected a bool like the default {default!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"override {key}={value!r}: expected an int like the default {default!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"override {key}={value!r}: expected a number like the default {default!r}")
        return float(value)
    if isinstance(default, (tuple, list)):
        if not isinstance(value, (tuple, list)):
            raise ValueError(f"override {key}={value!r}: expected a sequence like the default {default!r}")
        return type(default)(value)
    if isinstance(default, str):
        return str(value)
    if isinstance(default, Mapping):
        raise ValueError(f"override {key}: is a section; set one of its keys ({', '.join(sorted(default))})")
    return value


def apply_overrides(config: Mapping[str, Any], overrides: Iterable[str]) -> dict:
    """Returns a deep copy of ``config`` with ``overrides`` (``"a.b=value"`` strings) applied.

    Raises:
      ValueError: an override without ``=``, a key that is not in the config (the message lists
        the keys that are), or a value of the wrong type.
    """
    result = copy.deepcopy(dict(config))
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r} is not of the form key=value")
        key, text = item.split("=", 1)
        key = key.strip()
        parts = key.split(".")
        node = result
        for depth, part in enumerate(parts[:-1]):
            child = node.get(part) if isinstance(node, dict) else None
            if not isinstance(child, dict):
                prefix = ".".join(parts[: depth + 1])
                raise ValueError(f"unknown config key {prefix!r} in override {item!r}; known: {sorted(node)}")
            node = child
        leaf = parts[-1]
        if leaf not in node:
            raise ValueError(f"unknown config key {key!r} in override {item!r}; known here: {sorted(node)}")
        node[leaf] = _check_type(key, node[leaf], parse_value(text))
    return result
