"""Bounded tables of per-run state that no other traffic can empty.

A table holds at most `capacity` entries. A new key takes the place of the least recently
active entry only if that one has been idle for `idle_s`; otherwise the new key is refused
(`CapacityError`, which a node counts and reports) and every entry is kept: a flood of new run
ids (or lanes, or sessions) cannot evict the evidence of a run that is still sending.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator
from typing import Generic, TypeVar

from rlguard.protocol import ProtocolError

K = TypeVar("K")
V = TypeVar("V")


class CapacityError(ProtocolError):
    """A new run (or lane) refused: the table is full of entries active within `idle_s`."""


class BoundedTable(Generic[K, V]):
    """Entries by key, least recently active first; bounded, evicting only the idle."""

    def __init__(self, capacity: int, idle_s: float, what: str) -> None:
        self.capacity = capacity
        self.idle_s = idle_s
        self.what = what
        self._items: OrderedDict[K, tuple[V, float]] = OrderedDict()
        self.refused = 0
        self.evicted = 0

    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, key: K) -> bool:
        return key in self._items

    def get(self, key: K, now: float | None = None) -> V | None:
        """The entry of `key`, marked active now; None if absent."""
        item = self._items.get(key)
        if item is None:
            return None
        self._items[key] = (item[0], time.monotonic() if now is None else now)
        self._items.move_to_end(key)
        return item[0]

    def admit(self, key: K, make: Callable[[], V], now: float | None = None,
              on_evict: Callable[[K, V], None] | None = None) -> V:
        """The entry of `key`, made if absent; `CapacityError` if there is no idle room."""
        now = time.monotonic() if now is None else now
        value = self.get(key, now)
        if value is not None:
            return value
        if len(self._items) >= self.capacity:
            oldest, (old, last) = next(iter(self._items.items()))
            if now - last < self.idle_s:
                self.refused += 1
                msg = (f"{self.what} {key!r} refused: {self.capacity} {self.what}s active "
                       f"within {self.idle_s:g} s are kept ({self.refused} refused)")
                raise CapacityError(msg)
            del self._items[oldest]
            self.evicted += 1
            if on_evict is not None:
                on_evict(oldest, old)
        value = make()
        self._items[key] = (value, now)
        return value

    def admit_many(self, keys: Iterable[K], make: Callable[[], V], now: float | None = None,
                   on_evict: Callable[[K, V], None] | None = None) -> list[V]:
        """`admit` of each key in turn, all at one time (a block's lanes): the entries there
        are marked active in place, a call a key fewer than `admit` and `get` take."""
        now = time.monotonic() if now is None else now
        items = self._items
        out = []
        for key in keys:
            item = items.get(key)
            if item is None:
                out.append(self.admit(key, make, now, on_evict))
                continue
            items[key] = (item[0], now)
            items.move_to_end(key)
            out.append(item[0])
        return out

    def pop(self, key: K) -> V | None:
        item = self._items.pop(key, None)
        return None if item is None else item[0]

    def idle(self, now: float | None = None, idle_s: float | None = None
             ) -> Iterator[tuple[K, V]]:
        """Entries idle for `idle_s` (default the table's) or more, least recently active
        first."""
        now = time.monotonic() if now is None else now
        idle_s = self.idle_s if idle_s is None else idle_s
        for key, (value, last) in self._items.items():
            if now - last < idle_s:
                return
            yield key, value

    def items(self) -> Iterator[tuple[K, V]]:
        for key, (value, _) in self._items.items():
            yield key, value
