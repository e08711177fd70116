"""A (left, right) pair: indexable like a tuple and named like a record."""

from __future__ import annotations

from typing import NamedTuple

# tuple_new(Pair, (left, right)) builds a Pair (or any NamedTuple) straight from a tuple, without
# NamedTuple.__new__'s argument handling: a third of the cost of Pair(left, right), which
# matters on the loop's hot path (several per 1 kHz period).
tuple_new = tuple.__new__


class Pair(NamedTuple):
    left: float
    right: float

    def swapped(self) -> Pair:
        """The mirror image: left and right exchanged."""
        return Pair(self.right, self.left)
