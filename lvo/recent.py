"""A memory of the last few entries by key (the stages' per-frame caches)."""

from __future__ import annotations

import logging
from typing import Generic, TypeVar

logger = logging.getLogger(__name__)

__all__ = ["Recent"]

K = TypeVar("K")
V = TypeVar("V")


class Recent(Generic[K, V]):
    """At most ``keep`` entries; putting one more forgets the oldest put (insertion order)."""

    def __init__(self, keep: int):
        self._items: dict[K, V] = {}
        self.trim(keep)

    def get(self, key: K) -> V | None:
        return self._items.get(key)

    def put(self, key: K, value: V) -> None:
        self._items.pop(key, None)  # a key put again counts as the newest
        self._items[key] = value
        self.trim(self.keep)

    def trim(self, keep: int) -> None:
        """Remember at most ``keep`` entries from now on (the oldest go first)."""
        if keep < 1:
            raise ValueError(f"keep must be at least 1, got {keep}")
        self.keep = int(keep)
        while len(self._items) > self.keep:  # insertion order: the oldest first
            del self._items[next(iter(self._items))]

    def __len__(self) -> int:
        return len(self._items)
