"""Imported by the measurement workers' fork server (:data:`flowmotion.parallel.PRELOAD`): the
measurement code imported and every compiled kernel of a default measurement loaded
(:func:`flowmotion.measure.warm_up`) once, in the server, so that each worker forked from it
starts warm instead of paying the kernels' loading (or, on a machine's first run, their
compilation) on its first pair."""

from .measure import warm_up

try:
    warm_up()
except Exception:  # noqa: BLE001 - a worker then loads the kernels on its first pair, as without this
    pass
