"""Driving the stages that are generators of progress: each yields progress items as it works
and returns its result (``StopIteration.value``). :func:`drain` runs one to its end for a
caller that only wants the result (and maybe a callback per item); :func:`relay` re-yields one
stage's items in the enclosing stage's own form, for ``result = yield from relay(...)``.
"""

from __future__ import annotations

from typing import Callable, Generator, TypeVar

R = TypeVar("R")


def drain(generator: Generator[object, None, R],
          on_item: Callable[[object], None] | None = None) -> R:
    """Run ``generator`` to its end, passing each item it yields to ``on_item``; its return
    value."""
    while True:
        try:
            item = next(generator)
        except StopIteration as stop:
            return stop.value
        if on_item is not None:
            on_item(item)


def relay(generator: Generator[tuple, None, R], wrap: Callable[..., object]):
    """Yield ``wrap(*item)`` for each tuple ``generator`` yields; return its return value."""
    while True:
        try:
            item = next(generator)
        except StopIteration as stop:
            return stop.value
        yield wrap(*item)
