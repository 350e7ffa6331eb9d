"""Frozen data whose lists cannot be changed either: a frozen dataclass holds tuples where
its plain form (validated, hashed, written as TOML or JSON) holds lists."""

from __future__ import annotations

import dataclasses


def frozen(value):
    """Lists as tuples, all the way down."""
    if isinstance(value, (list, tuple)):
        return tuple(frozen(v) for v in value)
    return value


def plain(value):
    """Tuples back to lists, all the way down (dicts kept as dicts)."""
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    return value


class FrozenLists:
    """A base of frozen dataclasses whose list fields become tuples when built
    (``cfg.robustness.severities.append(9)`` fails instead of changing every later
    reader's config)."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, list):
                object.__setattr__(self, f.name, frozen(value))
