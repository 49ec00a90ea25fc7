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


def _force_exit_watch(grace_s: float):
    """A thread that ends the process when a second signal is not taken within ``grace_s``.

    Python runs a signal handler only between bytecodes of the main thread: while that thread
    is in a long C call (numba compiling a kernel on the first run: 30 s and more) neither
    the first nor the second signal was taken. The C-level handler writes each signal's number
    to the wake-up file descriptor at once, so this thread sees the signals as they come; after
    the second one it waits ``grace_s`` for the normal way out (the handler's exception, the
    files closed) and then exits with the signal's code. Rows already written stay; a
    summary.json written before then still says ``running`` (what a killed run says).
    Returns a function that stops the watch."""
    import os
    import socket

    reader, writer = socket.socketpair()
    reader.setblocking(True)
    writer.setblocking(False)
    try:
        previous_fd = signal.set_wakeup_fd(writer.fileno(), warn_on_full_buffer=False)
    except (ValueError, OSError):  # not the main thread, or no wake-up fd here
        reader.close()
        writer.close()
        return lambda: None
    stopped = threading.Event()

    def watch():
        seen = []
        while not stopped.is_set():
            try:
                data = reader.recv(64)
            except OSError:
                return
            if not data:
                return
            seen += [b for b in data if b in (signal.SIGINT, signal.SIGTERM)]
            if len(seen) >= 2:
                if stopped.wait(grace_s):
                    return
                terminated = seen[-1] == signal.SIGTERM
                word = "terminated" if terminated else "interrupted"
                os.write(2, f"flowmotion: {word} at once (a second signal while the run could not stop between "
                            f"pairs; its rows so far are written, summary.json may still say 'running')\n".encode())
                os._exit(143 if terminated else 130)

    threading.Thread(target=watch, name="flowmotion-signal-watch", daemon=True).start()

    def stop():
        stopped.set()
        try:
            signal.set_wakeup_fd(previous_fd)
        except (ValueError, OSError):
            pass
        writer.close()
        reader.close()

    return stop


@contextmanager
def stop_on_signals(force_exit_after: Optional[float] = None):
    """SIGINT and SIGTERM become stop requests while the block runs (main thread only); one
    that is ignored (``SIG_IGN``, as a parent hands SIGINT to a background job) stays ignored.

    With ``force_exit_after`` (seconds; the command line's choice), a second signal that is
    not taken within that time (the main thread in a long C call) ends the process
    (:func:`_force_exit_watch`)."""
    global _requested
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _requested = None
    stop_watch = _force_exit_watch(force_exit_after) if force_exit_after is not None else (lambda: None)

    def handler(signum, frame):
        kind = Terminated if signum == signal.SIGTERM else Interrupted
        if _requested is not None:  # the second signal: stop now
            raise kind(f"stopped by {signal.Signals(signum).name}")
        request_stop(kind)

    # A signal ignored (SIG_IGN: by the parent, a background job's SIGINT) stays ignored: handled, it
    # would stop the run for a Ctrl-C meant for another program.
    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)
                if signal.getsignal(s) is not signal.SIG_IGN}
    try:
        yield
    finally:
        stop_watch()
        for s, h in previous.items():
            signal.signal(s, h)
        _requested = None
