"""Frozen configuration dataclasses <-> JSON, and their numeric leaves as FMU parameters.

The builder stores the model's configuration objects (``MechanicsConfig``,
``BiologyParams``) in ``resources/model/fmu_config.json`` as a tree of
``{"__class__": "module.Class", field: value, ...}``. The slaves expose every
numeric leaf as an FMU parameter named by its dotted path (``materials.cortical.lam``)
and rebuild the objects from the tree with the parameter values substituted, so the
defaults are never typed twice and validation stays in the numerics' ``__post_init__``.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
from collections.abc import Mapping
from typing import Any

__all__ = ["to_tree", "from_tree", "numeric_leaves", "replace_leaves", "dumps", "loads"]


def to_tree(obj: Any) -> Any:
    """Turn a (nested) frozen dataclass into JSON-ready dicts with ``__class__`` tags."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        cls = type(obj)
        out: dict[str, Any] = {"__class__": f"{cls.__module__}.{cls.__qualname__}"}
        for f in dataclasses.fields(obj):
            if f.init:
                out[f.name] = to_tree(getattr(obj, f.name))
        return out
    if isinstance(obj, Mapping):
        return {str(k): to_tree(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_tree(v) for v in obj]
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if hasattr(obj, "item"):  # numpy scalar
        return obj.item()
    raise TypeError(f"cannot store {type(obj).__name__} value {obj!r} in the FMU configuration")


def from_tree(tree: Any) -> Any:
    """Rebuild the objects of :func:`to_tree` (dataclass ``__init__`` validates)."""
    if isinstance(tree, dict):
        kwargs = {k: from_tree(v) for k, v in tree.items() if k != "__class__"}
        if "__class__" in tree:
            module, _, name = tree["__class__"].rpartition(".")
            cls = getattr(importlib.import_module(module), name)
            return cls(**kwargs)
        return kwargs
    if isinstance(tree, list):
        return tuple(from_tree(v) for v in tree)
    return tree


def numeric_leaves(tree: Any, prefix: str = "") -> dict[str, int | float]:
    """Dotted path -> value for every int/float leaf (bools excluded), in tree order."""
    out: dict[str, int | float] = {}
    if isinstance(tree, dict):
        for k, v in tree.items():
            if k == "__class__":
                continue
            out.update(numeric_leaves(v, f"{prefix}{k}."))
    elif isinstance(tree, (int, float)) and not isinstance(tree, bool):
        out[prefix[:-1]] = tree
    return out


def replace_leaves(tree: Any, values: Mapping[str, Any], prefix: str = "") -> Any:
    """Copy of ``tree`` with the leaves at the dotted paths of ``values`` replaced."""
    if isinstance(tree, dict):
        return {
            k: (v if k == "__class__" else replace_leaves(v, values, f"{prefix}{k}."))
            for k, v in tree.items()
        }
    key = prefix[:-1]
    return values.get(key, tree)


def dumps(**objects: Any) -> str:
    """JSON text of named configuration objects."""
    return json.dumps({k: to_tree(v) for k, v in objects.items()}, indent=2)


def loads(text: str) -> dict[str, Any]:
    """Parse the JSON of :func:`dumps` into trees (objects not yet rebuilt)."""
    return json.loads(text)
