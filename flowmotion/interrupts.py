"""SIGINT and SIGTERM as requests to stop between frame pairs.

The command line installs :func:`stop_on_signals` around a run: the first SIGINT (Ctrl-C) or
SIGTERM (``kill``, ``timeout``, a batch system) only records the request, and the run raises
:class:`~flowmotion.errors.Interrupted` or :class:`~flowmotion.errors.Terminated` at the next
pair boundary (:func:`raise_if_stopped`), so every file holds whole pairs and summary.json
counts exactly what motion.csv holds. A second signal raises at once.

Without the context (a notebook), Ctrl-C raises ``KeyboardInterrupt`` wherever Python is,
and the run still closes every file and records ``interrupted``.
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager
from typing import Optional

from .errors import Interrupted, Terminated

__all__ = ["stop_on_signals", "raise_if_stopped", "stop_requested", "request_stop"]

_requested: Optional[type] = None


def stop_requested() -> Optional[type]:
    """The exception type of a pending stop request (``Interrupted``/``Terminated``), or None."""
    return _requested


def request_stop(kind: type = Interrupted) -> None:
    """Ask the running pipeline to stop at the next pair boundary."""
    global _requested
    _requested = kind


def raise_if_stopped() -> None:
    """Raise the pending stop request, if any (called between pairs)."""
    if _requested is not None:
        raise _requested(f"stopped by {'SIGTERM' if _requested is Terminated else 'SIGINT'}")


@contextmanager
def stop_on_signals():
    """SIGINT and SIGTERM become stop requests while the block runs (main thread only)."""
    global _requested
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _requested = None

    def handler(signum, frame):
        kind = Terminated if signum == signal.SIGTERM else Interrupted
        if _requested is not None:  # the second signal: stop now
            raise kind(f"stopped by {signal.Signals(signum).name}")
        request_stop(kind)

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        _requested = None
