"""The scheme registry: `firmware.scheme` -> `Scheme` (config keys, design, controller, error norm, bound).

A new scheme: one module in this package defining a `Scheme`, plus one line in REGISTRY below.
"""

from __future__ import annotations

from . import ch2, ch5, ch6
from .base import Bound, Design, DesignInputs, Scheme, table_from_json, table_to_json

REGISTRY: dict[str, Scheme] = {
    s.name: s for s in (ch5.SCHEME, ch6.HIERARCHICAL, ch6.NONHIERARCHICAL, ch2.ROBUST, ch2.ADAPTIVE)
}


def get(name: str) -> Scheme:
    return REGISTRY[name]


__all__ = ["REGISTRY", "Bound", "Design", "DesignInputs", "Scheme", "get", "table_from_json", "table_to_json"]
