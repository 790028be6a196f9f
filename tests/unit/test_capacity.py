"""`BoundedTable.admit_many` (a block's lanes) does what `admit` of each key in turn does:
the same entries, the same order of activity, the same refusal and eviction."""

from __future__ import annotations

import itertools

import pytest

from rlguard.services.nodes.capacity import BoundedTable, CapacityError


def _table() -> BoundedTable[int, str]:
    table: BoundedTable[int, str] = BoundedTable(4, idle_s=10.0, what="lane")
    for key, now in ((0, 0.0), (1, 1.0), (2, 2.0)):
        table.admit(key, lambda k=key: f"v{k}", now)  # type: ignore[misc]
    return table


def _state(table: BoundedTable[int, str]) -> list[tuple[int, tuple[str, float]]]:
    return list(table._items.items())


@pytest.mark.parametrize(("keys", "now"), [([2, 0, 5], 5.0), ([1, 6, 7], 5.0),
                                           ([1, 6, 7], 20.0), ([], 5.0)])
def test_admit_many_is_admit_of_each_key_in_turn(keys: list[int], now: float) -> None:
    one, many = _table(), _table()
    made = itertools.count()
    evicted_one: list[int] = []
    evicted_many: list[int] = []

    def make() -> str:
        return f"new{next(made)}"

    outcome_one: list[str] | type[Exception]
    try:
        outcome_one = [one.admit(k, make, now, lambda k, _: evicted_one.append(k))
                       for k in keys]
    except CapacityError:
        outcome_one = CapacityError
    made = itertools.count()
    outcome_many: list[str] | type[Exception]
    try:
        outcome_many = many.admit_many(keys, make, now, lambda k, _: evicted_many.append(k))
    except CapacityError:
        outcome_many = CapacityError
    assert outcome_many == outcome_one
    assert _state(many) == _state(one)
    assert evicted_many == evicted_one
    assert (many.refused, many.evicted) == (one.refused, one.evicted)


def test_the_cases_reach_refusal_and_eviction() -> None:
    """The cases above are not all the easy one: at 5 s the fifth key is refused (every entry
    active within 10 s), at 20 s it evicts the least recently active."""
    table = _table()
    with pytest.raises(CapacityError):
        table.admit_many([1, 6, 7], str, 5.0)
    assert table.refused == 1
    table = _table()
    table.admit_many([1, 6, 7], str, 20.0)
    assert table.evicted == 1 and 0 not in table
