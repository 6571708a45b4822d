"""Results computed once per process from immutable inputs (the stability check, the schema,
the generated codecs), kept in a bounded map that threads may share."""

from __future__ import annotations

import threading
from collections.abc import Callable, Hashable
from typing import Generic, TypeVar

V = TypeVar("V")


class Memo(Generic[V]):
    """At most ``limit`` results by key, the oldest made dropped first.

    ``make`` runs outside the lock: two threads asking for one key at once may both make it,
    and the first kept wins; what they made is equal either way (the inputs are immutable).
    """

    def __init__(self, limit: int):
        self.limit = limit
        self._made: dict[Hashable, V] = {}
        self._lock = threading.Lock()

    def get(self, key: Hashable, make: Callable[[], V]) -> V:
        """The result kept for ``key``, else ``make()`` kept; an unhashable key (a TypeError)
        is made every time and never kept."""
        try:
            with self._lock:
                made = self._made.get(key)
        except TypeError:
            return make()
        if made is not None:
            return made
        made = make()
        with self._lock:
            while len(self._made) >= self.limit:
                del self._made[next(iter(self._made))]
            return self._made.setdefault(key, made)

    def clear(self) -> None:
        with self._lock:
            self._made.clear()

    def __len__(self) -> int:
        return len(self._made)
