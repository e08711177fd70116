"""A (left, right) pair: indexable like a tuple and named like a record."""

from __future__ import annotations

from typing import NamedTuple


class Pair(NamedTuple):
    left: float
    right: float

    def swapped(self) -> Pair:
        """The mirror image: left and right exchanged."""
        return Pair(self.right, self.left)
