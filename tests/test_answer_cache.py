"""The bounded cache of encoded trace answers (app.api.answer_cache)."""

from __future__ import annotations

import pytest

from app.api.answer_cache import AnswerCache

pytestmark = pytest.mark.unit


def test_keeps_answers_within_its_bytes_dropping_the_least_recently_used() -> None:
    cache = AnswerCache(max_bytes=10)
    cache.put("a", b"1234")
    cache.put("b", b"5678")
    assert cache.get("a") == b"1234"  # now "b" is the least recently used
    cache.put("c", b"90ab")
    assert cache.get("b") is None and cache.get("a") == b"1234" and cache.get("c") == b"90ab"
    assert cache.size_bytes == 8 and len(cache) == 2
    assert (cache.hits, cache.misses) == (3, 1)


def test_a_new_answer_for_a_key_replaces_the_old_one_in_the_count() -> None:
    cache = AnswerCache(max_bytes=10)
    cache.put("a", b"12345678")
    cache.put("a", b"12")
    assert cache.size_bytes == 2 and cache.get("a") == b"12"


def test_an_answer_larger_than_the_cache_is_not_kept() -> None:
    cache = AnswerCache(max_bytes=4)
    cache.put("a", b"123")
    cache.put("big", b"12345")
    assert cache.get("big") is None and cache.get("a") == b"123"


def test_refuses_a_negative_size() -> None:
    with pytest.raises(ValueError, match="max_bytes"):
        AnswerCache(max_bytes=-1)
