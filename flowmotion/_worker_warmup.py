"""Imported by the measurement workers' fork server (:data:`flowmotion.parallel.PRELOAD`): the
measurement code imported and every compiled kernel of a default measurement loaded
(:func:`flowmotion.measure.warm_up`) once, in the server, so that each worker forked from it
starts warm instead of paying the kernels' loading (or, on a machine's first run, their
compilation) on its first pair.

It also quiets one message of the fork server's children: a worker forked for a pool whose
owner has just stopped (a signal while the workers start) finds the pool's semaphores already
removed and printed ``FileNotFoundError`` from ``SemLock.__setstate__`` (its C ``_rebuild``)
on the user's terminal, after flowmotion's own one-line message. Nothing is lost there (the owner is gone); any other
error of a child is printed as before."""

import sys

from .measure import warm_up


def _quiet_orphaned_worker(kind, value, tb, _default=sys.excepthook) -> None:
    if isinstance(value, FileNotFoundError):
        frame = tb
        while frame is not None:
            code = frame.tb_frame.f_code
            # SemLock.__setstate__ (multiprocessing/synchronize.py) calls the C _rebuild
            if code.co_name == "__setstate__" and code.co_filename.endswith("synchronize.py"):
                return  # the pool's owner is gone: the worker it asked for is not needed
            frame = frame.tb_next
    _default(kind, value, tb)


sys.excepthook = _quiet_orphaned_worker  # in the fork server: inherited by every child it forks

try:
    warm_up()
except Exception:  # noqa: BLE001 - a worker then loads the kernels on its first pair, as without this
    pass
