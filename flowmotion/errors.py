"""The errors flowmotion raises for expected failures, one type per input area.

Every expected failure is a :class:`FlowmotionError` whose message names the file and the
field; ``exit_code`` is the command line's exit code for it (docs/pipeline.md, "When
things go wrong"). Anything else that escapes is a bug (exit 1).

========================  ====  ==================================================
error                     exit  raised for
========================  ====  ==================================================
``OptionsError``          2     a setting out of range or of the wrong kind
``SourceError``           3     a video or image sequence that cannot be read
``CameraError``           3     a camera file or camera parameters that cannot be used
``TimestampsError``       3     a timestamps file that cannot be used
``GroundTruthError``      3     a ground-truth or gyroscope file that cannot be read
``RunFileError``          3     a run directory's files (``eval``) that cannot be read
``OutputError``           4     an output location that cannot be written
``OutputExistsError``     4     an output directory that is not empty (``--overwrite``)
``TruncatedInputError``   5     the input ended before the frames its container declares
``NotObservableError``    6     the clip does not determine what was asked of it
                                (``--camera auto``: the focal length)
========================  ====  ==================================================

The input errors derive from ``ValueError`` too, so ``except ValueError`` in older callers
still catches them.
"""

from __future__ import annotations

__all__ = ["FlowmotionError", "OptionsError", "InputError", "SourceError", "CameraError", "TimestampsError",
           "GroundTruthError", "RunFileError", "OutputError", "OutputExistsError", "TruncatedInputError",
           "NotObservableError", "Interrupted", "Terminated"]


class FlowmotionError(Exception):
    """Base of flowmotion's expected failures."""

    exit_code = 1


class OptionsError(FlowmotionError, ValueError):
    """A setting out of range or of the wrong kind (bad usage)."""

    exit_code = 2


class InputError(FlowmotionError, ValueError):
    """An input that cannot be read or used."""

    exit_code = 3


class SourceError(InputError):
    """A video or image sequence that cannot be read."""


class CameraError(InputError):
    """A camera file or camera parameters that cannot be used."""


class TimestampsError(InputError):
    """A timestamps file that cannot be used."""


class GroundTruthError(InputError):
    """A ground-truth trajectory or gyroscope log that cannot be read."""


class RunFileError(InputError):
    """A run directory's file (motion.csv, summary.json) that cannot be read."""


class OutputError(FlowmotionError, OSError):
    """An output location that cannot be written."""

    exit_code = 4


class OutputExistsError(OutputError):
    """The output directory exists and is not empty (and ``overwrite`` was not given)."""


class TruncatedInputError(SourceError):
    """The input ended before the frames its container declares (a cut or corrupt stream).

    Raised after every pair before the break has been written: the outputs are valid and
    summary.json's status is ``truncated``.
    """

    exit_code = 5


class NotObservableError(FlowmotionError):
    """The clip does not determine the focal length (``--camera auto``, ``flowmotion
    calibrate``): pure translation, rotation about the optical axis only, a static camera, too
    short a clip, or pairs that disagree. Never guessed through: give a calibration, or allow
    an assumed field of view (``--camera auto --hfov DEG``)."""

    exit_code = 6


class EngineError(FlowmotionError):
    """The engine cannot go on: a Dask cluster without workers, a run's worker process that died."""

    exit_code = 1


class Interrupted(KeyboardInterrupt):
    """SIGINT (Ctrl-C), raised between pairs; summary.json says ``interrupted`` (exit 130)."""

    exit_code = 130
    status = "interrupted"


class Terminated(Interrupted):
    """SIGTERM (a batch system, ``timeout``, ``kill``); summary.json says ``terminated`` (exit 143)."""

    exit_code = 143
    status = "terminated"
