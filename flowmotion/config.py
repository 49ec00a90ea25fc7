"""A run's settings, each written once.

Every setting of a run that is not per input — the flow, its sampling, the estimator, the
status policy's thresholds, the tracking's scale, the smoothing, the outputs — is one
:class:`Setting` of :data:`SETTINGS`: its name (the :class:`flowmotion.RunOptions` field), its
command-line flag, default, kind, range or choices, unit, help text and help panel. From it:

- :class:`flowmotion.RunOptions`' defaults (:data:`DEFAULTS`);
- the options of ``flowmotion run`` *and* ``flowmotion batch`` (``cli/options.py``: the same
  flags, defaults, checks and help panels in both);
- a batch manifest's columns (:func:`manifest_columns`, read by :func:`parse_text`) and a
  ``--config FILE.toml``'s keys (:func:`settings_from_toml`);
- the checks of every value (:func:`check`, called by
  :func:`flowmotion.pipeline.validate_options` for the library and the command line alike);
- the options table of docs/cli.md (:func:`options_table`; ``tests/test_config.py`` checks
  that the document is current).

What is per input (the input, its camera, ground truth and frame times, masks, the output
folder) and how a run is carried out (``--jobs``; batch's ``--workers``) are the commands' own.

This module imports nothing numerical: ``flowmotion --help`` reads it. The flow methods are
read from their registry (:data:`flowmotion.flow.FLOW_METHODS`, import-light); the other
choices are spelled out here, because their registries live beside numerics
(``ESTIMATORS``, ``FB_CHECKS``, ...), and ``tests/test_config.py`` checks that they are the
same.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Optional

from .core.defaults import FLOW_PRECISION_PX, THRESHOLD_PX  # the estimator's own
from .core.status_policy import DEFAULT_POLICY  # the status rules' thresholds (import-light)
from .flow import DEFAULT_FLOW, FLOW_METHODS  # the registry of flow methods (import-light)

__all__ = ["Setting", "SETTINGS", "DEFAULTS", "PRESETS", "SECTIONS", "PANELS", "setting", "check", "parse_text", "registered_choices",
           "manifest_columns", "settings_from_toml", "options_table", "flag_of"]

# What a setting is about (summary.json groups nothing by it; docs/cli.md's table does) and the
# command line's help panels, in their order on screen.
SECTIONS = ("input", "flow", "sampling", "estimator", "status", "tracking", "smoothing", "outputs")
INPUT, FLOW, ESTIMATION, OUTPUTS, SMOOTHING, CAMERA = "Input", "Flow", "Estimation", "Outputs", "Smoothing", "Camera"
PANELS = (CAMERA, INPUT, FLOW, ESTIMATION, OUTPUTS, SMOOTHING)

KINDS = ("int", "float", "str", "bool", "choice", "size", "noise")


@dataclass(frozen=True)
class Setting:
    """One setting of a run.

    Attributes
    ----------
    name : str
        The :class:`flowmotion.RunOptions` field (and the key of a ``--config`` TOML file).
    section : str
        One of :data:`SECTIONS`.
    panel : str
        The command line's help panel (one of :data:`PANELS`).
    kind : str
        ``int``, ``float``, ``str``, ``bool``, ``choice`` (one of ``choices``), ``size``
        (``WxH`` on the command line, a ``(width, height)`` pair in the library) or ``noise``
        (a positive number or ``auto``).
    default
        The library's and the command line's default (None: not set).
    help : str
        What it does (the flag's help text; units in ``unit``).
    unit : str
        The value's unit or form as the help shows it (``PX``, ``HZ``, ``N``, ...).
    minimum, maximum : float or None
        The range of a number (None: unbounded on that side); ``lower_open``: the minimum
        itself is refused.
    choices : tuple of str
        The built-in choices (what ``--help`` lists).
    registry : str
        ``"module:NAME"`` of the registry the choices come from (a dict or tuple), read when a
        value is checked: a method registered by a notebook or a plugin
        (``flowmotion.flow.register_flow_method``, ``flowmotion.measure.register_estimator``) is
        accepted by RunOptions, manifests and ``--config`` files.
    flag : str or None
        The command-line flag (default: ``--`` and the name with dashes; a ``bool`` whose flag
        turns it off, such as ``--no-recording``, has ``inverted``).
    manifest : bool
        A batch manifest may give it per input (a column of the flag's name with underscores).
    command_line : bool
        On the command line at all (False: the library's only, e.g. ``seed``).
    """

    name: str
    section: str
    panel: str
    kind: str
    default: Any
    help: str
    unit: str = ""
    minimum: Optional[float] = None
    maximum: Optional[float] = None
    lower_open: bool = False
    choices: tuple = ()
    registry: str = ""
    flag: Optional[str] = None
    inverted: bool = False
    manifest: bool = True
    command_line: bool = True

    def __post_init__(self):
        if self.section not in SECTIONS:
            raise ValueError(f"setting {self.name}: section {self.section!r} is not one of {SECTIONS}")
        if self.panel not in PANELS:
            raise ValueError(f"setting {self.name}: panel {self.panel!r} is not one of {PANELS}")
        if self.kind not in KINDS:
            raise ValueError(f"setting {self.name}: kind {self.kind!r} is not one of {KINDS}")
        if (self.kind == "choice") != bool(self.choices):
            raise ValueError(f"setting {self.name}: choices belong to kind 'choice' only")

    @property
    def cli_flag(self) -> str:
        """The command-line flag (``--samples``, ``--no-recording``)."""
        return self.flag or "--" + self.name.replace("_", "-")

    @property
    def off_flag(self) -> str:
        """A flag's opposite (``--no-smooth``, ``--recording``): the command line can undo what a
        ``--config`` file or a preset set ("" for a setting that is not a flag)."""
        if self.kind != "bool":
            return ""
        if self.cli_flag.startswith("--no-"):
            return "--" + self.cli_flag[len("--no-"):]
        return "--no-" + self.cli_flag[2:]

    @property
    def column(self) -> str:
        """Its column in a batch manifest: the flag's name with underscores (``samples``)."""
        return self.cli_flag[2:].replace("-", "_")


# Ranges a number is refused beyond: large enough to mean "never" where a threshold is
# switched off by a large value (--ambiguity-px 1e9: never 'ambiguous').
NEVER = 1e12

SETTINGS: tuple = (
    # Input
    Setting("fps", "input", INPUT, "float", None, "Constant frame rate: frame i at i/fps s, overriding the video's "
            "timestamps (image sequences: required without a camera fps).", "HZ", 0.0, 100_000.0, lower_open=True),
    Setting("start", "input", INPUT, "int", 0, "First frame (input numbering).", "N", 0, 10**12),
    Setting("end", "input", INPUT, "int", None, "Stop before this frame.", "N", 0, 10**12, lower_open=True),
    Setting("stride", "input", INPUT, "int", 1, "Use every n-th frame.", "N", 0, 10**6, lower_open=True),
    Setting("resize", "input", INPUT, "size", None, "Process at this size (intrinsics scaled).", "WxH"),
    Setting("orientation", "input", INPUT, "choice", "sensor", "sensor: frames as stored, as calibrated; display: "
            "turned as the video's rotation tag says. omega and v are in the processed frames' axes.", "SIDE",
            choices=("sensor", "display")),
    Setting("rescale_camera", "input", CAMERA, "bool", False, "Scale intrinsics made for another image size.",
            flag="--rescale-camera"),
    # Flow and its sampling
    Setting("flow", "flow", FLOW, "choice", DEFAULT_FLOW, "Optical flow method (docs/flow_methods.md).", "METHOD",
            choices=tuple(FLOW_METHODS), registry="flowmotion.flow:FLOW_METHODS"),
    Setting("fb_check", "flow", FLOW, "choice", "dis-ultrafast", "Backward field of the forward-backward check: DIS "
            "ultrafast, the flow method itself (same), none, or escalate: DIS ultrafast, and the pairs it leaves in "
            "doubt measured again with the flow method itself (docs/fb_checks.md).", "CHECK",
            choices=("dis-ultrafast", "same", "none", "escalate"), registry="flowmotion.samples:FB_CHECKS"),
    Setting("fb_threshold_px", "flow", FLOW, "float", None, "Forward-backward error beyond which a sample is dropped "
            "(default: the check's own, 1.0 px for both built-in checks).", "PX", 0.0, 1000.0, lower_open=True,
            command_line=False),
    Setting("prewarp", "flow", FLOW, "choice", "auto", "auto: a second flow pass on the pair derotated by the first's "
            "estimate when it turns the image by more than --prewarp-min-px; pilot: one pass, derotated by a pilot "
            "estimate; off.", "MODE", choices=("auto", "pilot", "off")),
    Setting("prewarp_min_px", "flow", FLOW, "float", 10.0, "Image motion of the rotation above which a pair is "
            "derotated.", "PX", 0.0, 100_000.0),
    Setting("max_samples", "sampling", FLOW, "int", 2000, "Flow samples per frame pair.", "N", 16, 10_000_000,
            flag="--samples"),
    # Estimator
    Setting("estimator", "estimator", ESTIMATION, "choice", "flowmotion", "flowmotion, or a baseline for comparison.",
            "NAME", choices=("flowmotion", "linear", "heeger_jepson", "opencv"), registry="flowmotion.measure:ESTIMATORS"),
    Setting("threshold_px", "estimator", ESTIMATION, "float", THRESHOLD_PX, "RANSAC inlier threshold.", "PX", 0.0, 1000.0,
            lower_open=True),
    Setting("flow_precision_px", "estimator", ESTIMATION, "float", FLOW_PRECISION_PX, "Noise floor of the model tests (pixels per "
            "frame): a better fit than this is no evidence.", "PX", 0.0, 1000.0, lower_open=True, command_line=False),
    Setting("seed", "estimator", ESTIMATION, "int", 0, "Random seed of the hypotheses.", "N", 0, 2**63 - 1,
            command_line=False),
    Setting("regions", "estimator", ESTIMATION, "str", "4x4", "Region grid for the planar-flow analysis.", "CxR|none"),
    # Status policy
    Setting("ambiguity_px", "status", ESTIMATION, "float", DEFAULT_POLICY.ambiguity_px, "Status 'ambiguous' when another minimum that fits as "
            "well has a rotation moving the image by more than this.", "PX", 0.0, NEVER, lower_open=True),
    Setting("max_sigma_px", "status", ESTIMATION, "float", DEFAULT_POLICY.max_sigma_px, "Status 'uncertain' instead "
            "of 'ok' when the angular velocity's standard uncertainty moves the image by more than this per frame; "
            "also a pure rotation's with the translation that could hide in it, and the doubt that --fb-check "
            "escalate measures again (every rule: docs/status.md).", "PX", 0.0, NEVER, lower_open=True),
    Setting("max_sigma_ratio", "status", ESTIMATION, "float", DEFAULT_POLICY.max_sigma_ratio, "... or by more than R "
            "times the median of the run's general-motion pairs so far (once there are "
            f"{DEFAULT_POLICY.relative_sigma_pairs} of them). Large: off.", "R", 0.0, NEVER, lower_open=True),
    # Tracking: the trajectory's scale
    Setting("speed", "tracking", ESTIMATION, "float", None, "The first moving pair's speed, for a metric trajectory "
            "(later steps by the ratios between pairs).", "M/S", 0.0, 1e6, lower_open=True),
    Setting("plane_distance", "tracking", ESTIMATION, "float", None, "Distance to the dominant plane (height over "
            "ground), for metric scale.", "M", 0.0, 1e9, lower_open=True),
    # Smoothing
    Setting("smooth", "smoothing", SMOOTHING, "bool", False, "Also smooth omega and heading over time (Kalman filter "
            "+ fixed-lag RTS smoother with the per-pair covariances): motion.csv gains *_smooth columns, and "
            "trajectory_smoothed.tum; every file's rows are then written --smooth-lag pairs late "
            "(docs/smoothing.md).", flag="--smooth"),
    Setting("smooth_lag", "smoothing", SMOOTHING, "int", 30, "Pairs each row waits for later pairs before it is "
            "smoothed and written.", "N", 0, 10_000),
    Setting("smooth_model", "smoothing", SMOOTHING, "choice", "constant_acceleration", "Process model of omega (its "
            "noise: angular jerk; random_walk: angular acceleration).", "MODEL",
            choices=("constant_acceleration", "random_walk")),
    Setting("smooth_omega_noise", "smoothing", SMOOTHING, "noise", "auto", "Process noise of omega, rad/s^3 per "
            "sqrt(Hz) (random_walk: rad/s^2 per sqrt(Hz)), or 'auto': its maximum likelihood over the run's pairs so "
            "far.", "NOISE"),
    Setting("smooth_heading_noise", "smoothing", SMOOTHING, "noise", 0.15, "Process noise of the heading, 1/s per "
            "sqrt(Hz), or 'auto'.", "NOISE"),
    # Outputs
    Setting("gt_match", "outputs", OUTPUTS, "choice", "auto", "How ground-truth poses are matched to frames: auto "
            "matches by time (each frame takes the nearest pose within 0.02 s; a file without times by index) and "
            "refuses times that do not overlap the frames' (another clock); index: line k is frame k.", "BY",
            choices=("auto", "timestamp", "index")),
    Setting("gt_offset", "outputs", OUTPUTS, "float", 0.0, "Seconds added to the ground truth's times to put them on "
            "the frames' clock (frame time = ground-truth time + S).", "S", -1e10, 1e10),
    Setting("gt_format", "outputs", OUTPUTS, "choice", "tum", "Format of the ground truth (kitti: no times, frame k "
            "is line k).", "FORMAT", choices=("tum", "kitti", "euroc")),
    Setting("recording", "outputs", OUTPUTS, "bool", True, "Skip recording.rrd.", flag="--no-recording",
            inverted=True),
    Setting("recording_video", "outputs", OUTPUTS, "bool", False, "Reference an H.264/VP9/AV1 MP4 input in the "
            "recording instead of JPEG frames (smaller; the viewer needs FFmpeg).", flag="--recording-video"),
    Setting("image_every", "outputs", OUTPUTS, "int", None, "Log every n-th frame image in the recording (default: "
            "long inputs decimated to 300 images).", "N", 0, 10**9, lower_open=True, command_line=False),
)

_BY_NAME = {s.name: s for s in SETTINGS}
DEFAULTS: dict = {s.name: s.default for s in SETTINGS}

# Named configurations (``--preset``; as hloc keeps its confs): settings over the defaults, each a
# measured point of docs/presets.md (benchmarks/presets.py: accuracy and wall time on every
# sequence). A --config file and the flags given win over a preset. Each trades: no setting
# measured is better on every sequence (docs/presets.md says where each loses).
PRESETS: dict = {
    # the second, derotated flow pass off, half the samples, no region analysis: 0.76x the wall
    # time; fast turns lose most (synth fast_turn's omega median x2.7, TartanAir's +41 %)
    "fast": {"prewarp": "off", "max_samples": 1000, "regions": "none"},
    "default": {},
    # the backward field of the flow method itself and twice the samples: 1.3-1.5x the wall
    # time; TartanAir's RMS 0.218 -> 0.127 deg/frame, the ECD slider's RMS 0.357 -> 0.739
    "accurate": {"fb_check": "same", "max_samples": 4000},
}


def setting(name: str) -> Setting:
    """The :class:`Setting` of RunOptions field ``name``."""
    try:
        return _BY_NAME[name]
    except KeyError:
        raise KeyError(f"no setting {name!r}; the settings are {', '.join(_BY_NAME)}") from None


def flag_of(name: str) -> str:
    """The command-line flag of a RunOptions field (what messages name); a field without a
    setting: ``--`` and its name with dashes."""
    s = _BY_NAME.get(name)
    return s.cli_flag if s is not None else "--" + name.replace("_", "-")


def _range_text(s: Setting) -> str:
    low = "-inf" if s.minimum is None else f"{s.minimum:g}"
    high = "inf" if s.maximum is None else f"{s.maximum:g}"
    return f"{'(' if s.lower_open or s.minimum is None else '['}{low}, {high}]"


def check(s: Setting, value: Any, called: Optional[Callable[[str], str]] = None) -> None:
    """Refuse ``value`` for setting ``s`` unless it is of its kind, in its range or among its
    choices (None where the default is None). ``called(name)`` names the setting in the
    message (the command line's flags; default the field's name).

    Raises :class:`flowmotion.errors.OptionsError`.
    """
    from .errors import OptionsError

    name = (called or (lambda field: field))(s.name)
    if value is None and s.default is None:
        return
    if s.kind in ("int", "float"):
        ok = not isinstance(value, bool) and _is_number(value)
        if ok:
            v = float(value)
            ok = math.isfinite(v) and (s.minimum is None or (v > s.minimum if s.lower_open else v >= s.minimum)) \
                and (s.maximum is None or v <= s.maximum) and (s.kind == "float" or v == int(v))
        if not ok:
            what = "a whole number" if s.kind == "int" else "a number"
            raise OptionsError(f"{name} must be {what} in {_range_text(s)}, got {value!r}")
    elif s.kind == "bool":
        if not isinstance(value, bool):
            raise OptionsError(f"{name} must be True or False, got {value!r}")
    elif s.kind == "choice":
        choices = registered_choices(s)
        if value not in choices:
            raise OptionsError(f"{name} must be one of {', '.join(choices)}, got {value!r}")
    elif s.kind == "str":
        if not isinstance(value, str):
            raise OptionsError(f"{name} must be text, got {value!r}")
    # "size" and "noise" are checked where they are parsed (flowmotion.pipeline.validate_options)


def registered_choices(s: Setting) -> tuple:
    """The choices of setting ``s`` as its registry holds them now (the built-in ones without
    a registry)."""
    if not s.registry:
        return s.choices
    import importlib

    module, name = s.registry.split(":")
    return tuple(getattr(importlib.import_module(module), name))


def _is_number(value) -> bool:
    try:
        float(value)
    except (TypeError, ValueError):
        return False
    return not isinstance(value, (str, bytes))


MAX_FOCAL_PX = 1e6  # a camera's focal length (px) at most: beyond a 100 MP sensor behind a 1 deg lens
SIZE_RANGE_PX = (32, 16384)  # a processed frame's side (flowmotion.io.video.MIN_SIZE_PX: tests/test_config.py)


def parse_text(s: Setting, text: str, label: Optional[str] = None) -> Any:
    """The value of setting ``s`` written as text (a manifest's cell, the command line): a
    number, ``true``/``false`` (also ``1``/``0``, ``yes``/``no``), a choice, ``WxH``, a noise
    (number or ``auto``); checked (:func:`check`). An inverted flag's column holds the flag's
    own sense: ``no_recording`` true means ``recording`` False.

    Raises :class:`flowmotion.errors.OptionsError`.
    """
    from .errors import OptionsError

    text = text.strip()
    label = label or s.column
    if s.kind in ("int", "float"):
        try:
            if "_" in text:  # Python's int("1_000"): not how a number is written in a table
                raise ValueError(text)
            value = int(text) if s.kind == "int" else float(text)
        except ValueError:
            raise OptionsError(f"{label} must be {'a whole number' if s.kind == 'int' else 'a number'}, "
                               f"got {text!r}") from None
    elif s.kind == "bool":
        low = text.lower()
        if low not in ("true", "false", "1", "0", "yes", "no"):
            raise OptionsError(f"{label} must be true or false, got {text!r}")
        value = low in ("true", "1", "yes")
        value = not value if s.inverted else value
    elif s.kind == "size":
        import re

        m = re.fullmatch(r"(\d+)\s*[xX]\s*(\d+)", text)
        if not m:
            raise OptionsError(f"{label} must look like WIDTHxHEIGHT (e.g. 640x480), got {text!r}")
        value = (int(m.group(1)), int(m.group(2)))
        low, high = SIZE_RANGE_PX
        if not all(low <= v <= high for v in value):
            raise OptionsError(f"{label} {value[0]}x{value[1]} is out of range: {low} to {high} pixels a side")
    elif s.kind == "noise":
        if text == "auto":
            value = "auto"
        else:
            try:
                value = float(text)
            except ValueError:
                value = float("nan")
            if not (value > 0 and math.isfinite(value)):
                raise OptionsError(f"{label} must be a positive number or 'auto', got {text!r}")
    else:
        value = text
    check(s, value, lambda _: label)
    return value


def manifest_columns() -> tuple:
    """The columns a batch manifest may have besides its per-input ones (``input``,
    ``camera``, ``gt``, ``timestamps``): every setting's :attr:`Setting.column`."""
    return tuple(s.column for s in SETTINGS if s.manifest and s.command_line)


def settings_from_toml(path) -> dict:
    """RunOptions fields from a TOML file of settings (keys: the field names, or the flags'
    names with underscores, e.g. ``samples = 4000``; values of their kind; a table
    ``[flowmotion]`` or the top level). Unknown keys are refused: a typo must not fall back to
    a default.

    Raises :class:`flowmotion.errors.OptionsError` (unreadable file, unknown key, bad value).
    """
    import tomllib

    from .errors import OptionsError

    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except OSError as exc:
        raise OptionsError(f"cannot read --config {path or repr(str(path))}: {exc.strerror or exc}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:  # TOML is UTF-8
        raise OptionsError(f"--config {path} is not TOML (UTF-8 text): {exc}") from None
    if isinstance(data.get("flowmotion"), dict) and len(data) == 1:
        data = data["flowmotion"]
    by_key = {s.name: s for s in SETTINGS}
    by_key.update({s.column: s for s in SETTINGS if s.command_line})
    out = {}
    for key, value in data.items():
        s = by_key.get(key)
        if s is None:
            raise OptionsError(f"--config {path}: unknown setting {key!r} (the settings are "
                               f"{', '.join(s.column for s in SETTINGS if s.command_line)})")
        if s.name in out:
            raise OptionsError(f"--config {path}: {key!r} sets {s.column} a second time")
        if s.kind == "int" and not isinstance(value, int):  # TOML has integers: 2000.0 is not one
            raise OptionsError(f"--config {path}: {key} must be a whole number, got {value!r}")
        where = f"--config {path}: {key}"
        if s.kind == "size" and isinstance(value, str):
            value = parse_text(s, value, where)
        elif s.kind == "size" and isinstance(value, list):
            value = tuple(value)
        elif s.kind == "bool" and s.inverted and key == s.column and isinstance(value, bool):
            value = not value  # no_recording = true
        elif s.kind == "noise" and isinstance(value, str) and value != "auto":
            value = parse_text(s, value, where)
        check(s, value, lambda _: where)
        out[s.name] = value
    return out


def options_table(command_line_only: bool = True) -> str:
    """The Markdown table of the settings (docs/cli.md's, generated: ``python -m
    flowmotion.config``): flag, default, range or choices, manifest column, what it does."""
    rows = ["| flag | default | values | manifest column | section | what it does |", "|---|---|---|---|---|---|"]
    for s in SETTINGS:
        if command_line_only and not s.command_line:
            continue
        if s.kind == "bool":  # every flag is off unless given (--no-recording: recording on)
            default, values = "off", f"flag (`{s.off_flag}`: off)"
        else:
            default = "–" if s.default is None else f"`{s.default}`"
            if s.kind == "choice":
                values = ", ".join(f"`{c}`" for c in s.choices)
            elif s.kind in ("int", "float"):
                values = f"{'whole ' if s.kind == 'int' else ''}{_range_text(s)}"
            elif s.kind == "size":
                values = "`WxH`"
            elif s.kind == "noise":
                values = "> 0 or `auto`"
            else:
                values = s.unit
        unit = f" ({s.unit})" if s.unit and s.kind in ("int", "float") else ""
        text = s.help.replace("|", "\\|")
        rows.append(f"| `{s.cli_flag}`{unit} | {default} | {values} | `{s.column}` | {s.section} | {text} |")
    return "\n".join(rows) + "\n"


if __name__ == "__main__":  # python -m flowmotion.config: the table docs/cli.md holds
    print(options_table(), end="")
