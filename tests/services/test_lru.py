"""The serving caches' one eviction rule (services/lru.py): the least recently used goes first,
a read counts as a use and a peek does not."""

import pytest

from services.lru import LRU


def test_the_least_recently_used_entry_goes_first():
    cache: LRU[str, int] = LRU(2)
    cache.put("a", 1)
    cache.put("b", 2)
    assert cache.get("a") == 1  # a is now the most recent
    cache.put("c", 3)
    assert (cache.peek("b"), cache.values()) == (None, [1, 3])
    assert cache.peek("a") == 1
    cache.put("d", 4)  # the peek did not save a
    assert cache.values() == [3, 4] and len(cache) == 2
    assert cache.setdefault("c", lambda: 0) == 3 and cache.setdefault("e", lambda: 5) == 5
    assert cache.values() == [3, 5]
    cache.pop("c")
    cache.pop("missing")
    assert cache.values() == [5]
    with pytest.raises(ValueError, match="at least one"):
        LRU(0)
