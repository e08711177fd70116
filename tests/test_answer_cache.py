"""The bounded cache of encoded trace answers (app.api.answer_cache)."""

from __future__ import annotations

import threading

import pytest

from app.api.answer_cache import AnswerCache
from tests.helpers import eventually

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


def test_an_answer_asked_for_by_many_at_once_is_made_once() -> None:
    cache, release, made = AnswerCache(), threading.Event(), []

    def make() -> bytes:
        made.append(threading.get_ident())
        release.wait(10.0)  # every other caller arrives while this one makes it
        return b"answer"

    answers: list[bytes] = []
    callers = [threading.Thread(target=lambda: answers.append(cache.get_or_make("k", make)))
               for _ in range(8)]
    for caller in callers:
        caller.start()
    eventually(lambda: made, 10.0, message="the first caller making the answer")
    release.set()
    for caller in callers:
        caller.join(10.0)
    assert answers == [b"answer"] * 8 and len(made) == 1
    assert cache.get("k") == b"answer" and cache.misses == 1
    assert cache.get_or_make("k", make) == b"answer" and len(made) == 1  # kept


def test_when_making_fails_a_waiting_caller_makes_it_again() -> None:
    cache, release, calls = AnswerCache(), threading.Event(), []

    def make() -> bytes:
        calls.append(1)
        if len(calls) == 1:
            release.wait(10.0)
            raise ValueError("bad query")
        return b"second"

    errors: list[Exception] = []

    def first() -> None:
        try:
            cache.get_or_make("k", make)
        except ValueError as exc:
            errors.append(exc)

    maker = threading.Thread(target=first)
    maker.start()
    eventually(lambda: calls, 10.0, message="the first caller making the answer")
    waiter_answer: list[bytes] = []
    waiter = threading.Thread(target=lambda: waiter_answer.append(cache.get_or_make("k", make)))
    waiter.start()
    release.set()
    maker.join(10.0)
    waiter.join(10.0)
    assert [str(e) for e in errors] == ["bad query"] and waiter_answer == [b"second"]
    assert len(calls) == 2 and cache.get("k") == b"second"
