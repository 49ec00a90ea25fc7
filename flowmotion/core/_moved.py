"""Keyword arguments that moved into an options object: a call that still gives one gets a
TypeError naming where it went, not Python's bare "unexpected keyword argument"."""

from __future__ import annotations

import functools
from typing import Callable


def moved_keywords(moves: dict) -> Callable:
    """Decorate a function whose keyword arguments ``moves`` (name -> where it is now) moved."""
    def wrap(function: Callable) -> Callable:
        @functools.wraps(function)
        def call(*args, **kwargs):
            moved = [k for k in kwargs if k in moves]
            if moved:
                raise TypeError(f"{function.__name__}() no longer takes {', '.join(moved)}: "
                                + "; ".join(f"give {k} as {moves[k]}" for k in moved))
            return function(*args, **kwargs)
        return call
    return wrap


def into(options: str, names, argument: str) -> dict:
    """``{name: "<argument>=<options>(<name>=...)"}`` for each of ``names``."""
    return {name: f"{argument}={options}({name}=...)" for name in names}
