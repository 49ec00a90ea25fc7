"""Stage timing: one context manager instead of paired clock calls.

``with stage(timing, "track"):`` adds the block's CPU time (the calling thread's:
``time.thread_time``, what the stage costs whatever else the machine runs) to
``timing["track"]``; ``clock=time.perf_counter`` for wall time (decoding, which FFmpeg does on
threads of its own)."""

from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Callable, Iterator

__all__ = ["stage"]


@contextmanager
def stage(timing: dict, name: str, clock: Callable[[], float] = time.thread_time) -> Iterator[None]:
    """Add the seconds the block takes by ``clock`` to ``timing[name]`` (from 0), also when it
    raises."""
    t0 = clock()
    try:
        yield
    finally:
        timing[name] = timing.get(name, 0.0) + clock() - t0
