"""Pair measurements on every core, consumed in frame order through a bounded window.

Measurements are pure (:mod:`flowmotion.measure`), so any number of them can run at once;
the tracker needs them in order. :func:`ordered_map` keeps at most ``window`` tasks in
flight (memory stays flat however long the input), hands out results in input order and
re-raises a task's exception at its place in the order.

Backends: ``"process"`` (the pipeline's default with more than one job) runs the tasks in
worker processes started from a fork server that has imported the measurement code and
loaded its compiled kernels once (:data:`PRELOAD`; :func:`prestart_workers` starts it early,
while the input is opened); until the workers are up, the calling process measures the first
items itself, so that a short input does not wait seconds for them:
the estimator is numpy-bound Python, and in threads the GIL serialised it (measured on
TartanAir: two threads ran 1.28x one, the estimation time per pair doubled). Each frame is
sent to a worker once per pair (about 0.3 MB for 640x480 gray). ``"thread"`` needs no copies
and suits work that releases the GIL. In every worker each OpenCV call runs single-threaded
(``cv2.setNumThreads(1)``) and BLAS is limited to one thread (threadpoolctl), so ``jobs``
workers use ``jobs`` cores, not ``jobs`` times more threads than there are cores. Workers
ignore SIGINT and SIGTERM: an interruption is the caller's to handle (it stops taking results
and shuts the pool down; running tasks finish). A worker whose owner has gone (killed) exits
on its own: it polls the owner's process id.
"""

from __future__ import annotations

import os
import sys
from collections import deque
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from typing import Callable, Iterable, Iterator, Optional

__all__ = ["default_jobs", "ordered_map", "prestart_workers", "single_threaded_numerics", "BACKENDS"]

BACKENDS = ("thread", "process")
# imported once by the fork server, inherited by every worker: the measurement code, and its
# compiled kernels loaded (flowmotion._worker_warmup)
PRELOAD = ["flowmotion.measure", "flowmotion._worker_warmup"]


def default_jobs() -> int:
    """The cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


@contextmanager
def single_threaded_numerics():
    """BLAS/OpenMP pools limited to one thread while the block runs (threadpoolctl)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - a dependency; tolerate its absence
        yield
        return
    with threadpool_limits(limits=1):
        yield


def _ready() -> bool:
    return True


def _exit_with(owner: int) -> None:
    """A daemon thread that ends this worker when the process that owns the pool is gone
    (killed: SIGKILL leaves no time to shut the pool down). The worker's parent is the fork
    server, which outlives the owner, so the owner's pid is watched, not the parent's."""
    import threading
    import time

    def gone() -> bool:
        try:
            os.kill(owner, 0)
        except (ProcessLookupError, PermissionError):  # PermissionError: the pid now is another user's
            return True
        try:  # a killed owner its parent has not reaped yet is a zombie: gone too
            with open(f"/proc/{owner}/stat") as fh:
                return fh.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
        except (OSError, IndexError):
            return False

    def watch():
        while True:
            time.sleep(0.5)
            if gone():
                os._exit(0)

    threading.Thread(target=watch, name="flowmotion-parent-watch", daemon=True).start()


def _worker_init(initializer, initargs, owner: Optional[int] = None) -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    if owner is not None:
        _exit_with(owner)
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=1)
    except ImportError:  # pragma: no cover
        pass
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover
        pass
    if initializer is not None:
        initializer(*initargs)


_CONTEXT = None


def _terminate(pool: ProcessPoolExecutor, kill: bool = False) -> None:
    """Stop a process pool now (its workers terminated), so that interpreter exit does not wait on
    it. ``kill``: SIGKILL, for a broken pool - the workers ignore SIGTERM (the caller stops them),
    and CPython's manager thread of a pool whose worker died waits for the others to exit after
    sending them SIGTERM: without this, forever (a worker killed by the OOM killer hung the run)."""
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        try:
            process.kill() if kill else process.terminate()
        except (OSError, AttributeError):  # pragma: no cover - already gone
            pass
    pool.shutdown(wait=False, cancel_futures=True)


@contextmanager
def _main_module_hidden():
    """Workers must not re-run the caller's ``__main__`` (a script without a main guard would
    run again in every worker): while processes start, ``__main__`` looks like an
    interactive session's. The workers only need flowmotion's own modules."""
    main = sys.modules.get("__main__")
    saved = {k: getattr(main, k) for k in ("__file__", "__spec__") if main is not None and hasattr(main, k)}
    try:
        for k in saved:
            if k == "__spec__":
                main.__spec__ = None
            else:
                delattr(main, k)
        yield
    finally:
        for k, v in saved.items():
            setattr(main, k, v)


def _process_context():
    """A fork-server context that preloads the measurement code (started once per process)."""
    global _CONTEXT
    if _CONTEXT is None:
        import multiprocessing

        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(PRELOAD)
        _CONTEXT = ctx
    return _CONTEXT


def prestart_workers() -> None:
    """Start the workers' fork server now: it imports and warms the measurement code
    (:data:`PRELOAD`) while the caller opens its input, and the workers a process-backed
    :func:`ordered_map` starts later fork from it at once."""
    from multiprocessing import forkserver

    _process_context()
    with _main_module_hidden():
        forkserver.ensure_running()


def _start_pool(jobs: int, initializer, initargs) -> ProcessPoolExecutor:
    """A process pool of ``jobs`` started workers (forked from the warm fork server)."""
    with _main_module_hidden():
        pool = ProcessPoolExecutor(max_workers=jobs, mp_context=_process_context(), initializer=_worker_init,
                                   initargs=(initializer, initargs, os.getpid()))
        # Start every worker now, while __main__ is hidden (they start on demand otherwise).
        try:
            for f in [pool.submit(_ready) for _ in range(jobs)]:
                f.result()
        except BrokenProcessPool as exc:  # a worker died while starting: the others killed (they ignore SIGTERM)
            _terminate(pool, kill=True)
            raise _worker_died() from exc
        except BaseException:  # interrupted while starting: no half-started pool left to join at exit
            _terminate(pool)
            raise
    return pool


def ordered_map(fn: Callable, items: Iterable, jobs: int = 1, window: Optional[int] = None, backend: str = "thread",
                initializer: Optional[Callable] = None, initargs: tuple = ()) -> Iterator:
    """``fn(*item)`` for every item, in order, with up to ``jobs`` running at once.

    Parameters
    ----------
    fn : callable
        With ``backend="process"``: a module-level function (it is pickled by name).
    items : iterable of tuples
        Arguments; consumed lazily, at most ``window`` ahead of the result being handed out.
    jobs : int
        Workers; 1 runs everything in the calling thread.
    window : int, optional
        Tasks in flight (default ``4 * jobs``: room for pairs that take longer than others).
    backend : {"thread", "process"}
    initializer, initargs
        Called once in each worker (process backend), e.g. to receive settings once rather
        than with every task.

    Yields
    ------
    The results, in the order of ``items``. An exception raised by ``items`` itself (a
    truncated input) is raised after the results of every item before it. When the consumer stops early (an exception,
    an interruption, ``close()``), tasks not yet started are cancelled and running ones
    finish before the generator returns.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if jobs <= 1:
        if initializer is not None:
            initializer(*initargs)
        for item in items:
            yield fn(*item)
        return
    window = max(int(window or 4 * jobs), jobs)
    source = iter(items)
    if backend == "process":
        pool = yield from _while_workers_start(fn, source, jobs, initializer, initargs)
        if pool is None:  # the items ran out before the workers were up
            return
    else:
        if initializer is not None:
            initializer(*initargs)
        pool = ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="flowmotion-measure")
    yield from _pooled(fn, source, pool, window)


def _while_workers_start(fn: Callable, source: Iterator, jobs: int, initializer, initargs: tuple):
    """The process backend's start: the workers start in the background (importing and warming
    the measurement code takes seconds); meanwhile this process measures the first items
    itself, in order (yielded). Returns the pool once it is up, None when the items ran out
    first (the pool is then stopped, now or by the starter once it is up)."""
    import threading

    started: dict = {}
    lock = threading.Lock()

    def start() -> None:
        try:
            pool = _start_pool(jobs, initializer, initargs)
        except BaseException as exc:  # noqa: BLE001 - raised below, in the caller's thread
            started["error"] = exc
            return
        with lock:
            if started.get("abandoned"):
                _terminate(pool)
            else:
                started["pool"] = pool

    starter = threading.Thread(target=start, name="flowmotion-start-workers", daemon=True)
    starter.start()

    def discard() -> None:
        """The pool is not needed (the items ran out) or not wanted (the consumer stopped,
        an interruption): stopped if it is up, else stopped by the starter once it is -
        an interruption does not wait for the workers to start."""
        with lock:
            started["abandoned"] = True
            pool = started.pop("pool", None)
        if pool is not None:
            _terminate(pool)

    try:
        if initializer is not None and starter.is_alive():
            initializer(*initargs)
        while starter.is_alive():
            try:
                item = next(source)
            except StopIteration:
                discard()
                return None
            yield fn(*item)
    except BaseException:  # the consumer stopped early, an item failed, an interruption
        discard()
        raise
    starter.join()
    if "error" in started:
        raise started["error"]
    return started["pool"]


def _pooled(fn: Callable, source: Iterator, pool, window: int) -> Iterator:
    """``fn(*item)`` of the items left, on ``pool``, ``window`` in flight, in order; what is
    not started when the consumer stops is cancelled, and the pool shut down. A worker that dies
    (a broken process pool) ends it with :class:`flowmotion.errors.EngineError`."""
    inflight: deque[Future] = deque()
    exhausted = False
    source_error: Optional[Exception] = None
    try:
        while True:
            while not exhausted and len(inflight) < window:
                try:
                    item = next(source)
                except StopIteration:
                    exhausted = True
                    break
                except Exception as exc:  # noqa: BLE001 - raised after the items before it
                    exhausted, source_error = True, exc
                    break
                inflight.append(_submitted(pool, fn, item))
            if not inflight:
                if source_error is not None:
                    raise source_error
                return
            yield _result(inflight.popleft())
    finally:
        for f in inflight:
            f.cancel()
        if getattr(pool, "_broken", False):  # a worker died (killed, out of memory): the others are not waited for
            _terminate(pool, kill=True)
        else:
            pool.shutdown(wait=True, cancel_futures=True)


def _worker_died():
    """A worker process died (the pool is broken): the run cannot go on."""
    from .errors import EngineError

    return EngineError("a measuring worker process died (killed by a signal, or by the out-of-memory killer?): the "
                       "run stops, the pairs before it are written; --jobs 1 measures in this process")


def _submitted(pool, fn: Callable, item: tuple) -> Future:
    try:
        return pool.submit(fn, *item)
    except BrokenProcessPool as exc:
        raise _worker_died() from exc


def _result(future: Future):
    try:
        return future.result()
    except BrokenProcessPool as exc:
        raise _worker_died() from exc
