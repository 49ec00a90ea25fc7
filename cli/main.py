"""The ``flowmotion`` command: a thin layer over the library API (flowmotion.pipeline.run).

Exit codes (docs/pipeline.md, "When things go wrong"):
  0   success
  1   unexpected failure (a bug: rerun with --verbose for the traceback)
  2   bad usage or bad option values
  3   input cannot be read or used (video, images, camera, timestamps, ground truth, run files)
  4   output cannot be written (not empty without --overwrite, not a folder, not writable)
  5   the input ended early (a cut or corrupt stream): the pairs before are written
  6   the clip does not determine what was asked (--camera auto, calibrate: the focal length)
  130 interrupted by SIGINT (Ctrl-C); 143 terminated by SIGTERM (outputs so far are valid)

Expected failures are flowmotion.errors types, each with its exit code; the commands map
them by type (never by catching ValueError).
"""

from __future__ import annotations

from contextlib import ExitStack, contextmanager
import json
import math
import os
import re
import sys
import traceback
from pathlib import Path
from typing import Annotated, Optional

import typer

from flowmotion_cli.options import CONTROL_PANEL, RawSettings, choices_enum, one_of, with_settings
from flowmotion.config import CAMERA, ESTIMATION, INPUT, MAX_FOCAL_PX, OUTPUTS, flag_of, setting

SCHEDULER_TIMEOUT_S = 10  # --scheduler: how long to try to reach it

EXIT_OK, EXIT_FAILURE, EXIT_USAGE, EXIT_INPUT, EXIT_OUTPUT, EXIT_TRUNCATED, EXIT_INTERRUPTED, EXIT_TERMINATED = \
    0, 1, 2, 3, 4, 5, 130, 143

def _flags_take_no_value() -> None:
    """Help shows no ``<bool>`` beside a flag (``--help``, ``--overwrite``): it takes no value;
    arguments show their metavar alone, in the usage line without typer's braces."""
    from typer.core import TyperOption

    shown = TyperOption.display_type_rich

    def display_type_rich(self, ctx):
        if getattr(self, "is_flag", False) and not getattr(self, "count", False) and self.metavar is None:
            return None
        return shown(self, ctx)

    TyperOption.display_type_rich = display_type_rich

    from typer.core import TyperArgument

    argument_type = TyperArgument.display_type_rich
    usage_name = TyperArgument._usage_display_name

    def argument_display_type(self, ctx):  # an argument named by its metavar needs no type beside it
        return None if self.metavar is not None else argument_type(self, ctx)

    def argument_usage_name(self):  # INPUT, not {INPUT}: the POSIX way for a required argument
        return usage_name(self).replace("{", "").replace("}", "")

    TyperArgument.display_type_rich = argument_display_type
    TyperArgument._usage_display_name = argument_usage_name


def _one_line_usage_errors() -> None:
    """Usage errors (a bad choice, a missing argument) in one line, as every other error:
    ``flowmotion: Invalid value for '--flow': 'x' is not one of ... (see 'flowmotion run --help')``.

    typer imports its rich formatting (``typer.rich_utils``, rich's markdown: ~0.1 s) only to
    show help or an error; the one-line formatter is put in place when it is imported, so
    ``flowmotion version`` and a run never pay for it."""

    def one_line(error) -> None:
        ctx = getattr(error, "ctx", None)
        where = f" (see '{ctx.command_path} --help')" if ctx is not None else ""
        message = " ".join(error.format_message().replace("Value error, ", "").split())
        typer.echo(f"flowmotion: {message}{where}", err=True)

    def patch(rich_utils) -> None:
        rich_utils.rich_format_error = one_line

    if "typer.rich_utils" in sys.modules:
        patch(sys.modules["typer.rich_utils"])
    else:
        _after_import("typer.rich_utils", patch)


def _after_import(name: str, then) -> None:
    """Call ``then(module)`` once module ``name`` has been imported (a one-shot import hook)."""
    import importlib.abc
    import importlib.machinery

    class Finder(importlib.abc.MetaPathFinder):
        def find_spec(self, fullname, path, target=None):
            if fullname != name:
                return None
            sys.meta_path.remove(self)
            spec = importlib.machinery.PathFinder.find_spec(fullname, path)
            if spec is None or spec.loader is None:
                return spec
            run = spec.loader.exec_module

            def exec_module(module):
                run(module)
                then(module)

            spec.loader.exec_module = exec_module
            return spec

    sys.meta_path.insert(0, Finder())


_flags_take_no_value()
_one_line_usage_errors()

app = typer.Typer(
    name="flowmotion",
    help="Camera motion (angular velocity and heading) from optical flow. Exit codes: 0 ok, 1 failure, "
         "2 bad usage, 3 unreadable input, 4 output not writable or not empty, 5 input ended early, "
         "6 not observable from the clip (--camera auto), 130 interrupted, 143 terminated.",
    no_args_is_help=True,
    add_completion=True,
    pretty_exceptions_enable=False,
)


def _err(message: str) -> None:
    typer.echo(f"flowmotion: {message}", err=True)


def _fail(code: int, message: str, verbose: bool = False) -> None:
    if verbose:
        traceback.print_exc()
    _err(message)
    raise typer.Exit(code=code)


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("" if n == 1 else "s")


# True when the command line owns the process (cli/launch.py's entry sets it): only then may a
# command change what the process does with a signal for good; called in-process (typer's
# CliRunner, a Python caller) every handler is put back as the caller had it.
OWN_PROCESS = False
SECOND_SIGNAL_GRACE_S = 5.0  # a second Ctrl-C not taken in this time (a kernel compiling) ends the process
OUTPUT_FLAGS = ("--out", "-o", "--output")  # the options that name what a command writes


def path_refused(exc: BaseException, argv: Optional[list] = None) -> Optional[tuple[int, str]]:
    """The exit code and one-line message of a path the operating system refused (a name too
    long, permission denied on a folder on the way, a loop of links, a read-only or full file
    system): exit 4 when the path is one the command writes (under an ``--out``/``-o`` value),
    else 3 (an input that cannot be read). None for any other error."""
    import errno

    refused = {errno.ENAMETOOLONG, errno.EACCES, errno.EPERM, errno.ELOOP, errno.ENOTDIR, errno.EROFS,
               errno.ENOSPC, errno.EISDIR, errno.EDQUOT, errno.ENXIO, errno.EIO}
    if not isinstance(exc, OSError) or exc.errno not in refused:
        return None
    name = exc.filename if exc.filename is not None else exc.filename2
    argv = sys.argv[1:] if argv is None else argv
    outputs = [argv[i + 1] for i, a in enumerate(argv[:-1]) if a in OUTPUT_FLAGS]
    outputs += [a.split("=", 1)[1] for a in argv if a.startswith(tuple(f + "=" for f in OUTPUT_FLAGS))]
    text = str(name) if name is not None else ""

    def under(path: str) -> bool:
        return bool(path) and (text == path or text.startswith(path.rstrip("/") + "/"))

    writes = any(under(o) for o in outputs)
    shown = text if len(text) <= 120 else text[:60] + "..." + text[-40:]
    what = "cannot write" if writes else "cannot read"
    return (EXIT_OUTPUT if writes else EXIT_INPUT,
            f"{what} {shown}: {exc.strerror or exc}" if text else f"{what}: {exc.strerror or exc}")


def _is_file(path) -> bool:
    """``Path.is_file`` that says False where the OS refuses the path (a name too long)."""
    try:
        return Path(path).is_file()
    except OSError:
        return False


def _say_if_compiling(quiet: bool) -> None:
    """One line when this run compiles the numerical kernels (the first after an install or
    an update: one to two minutes of silence otherwise, and a rate and ETA that mislead)."""
    if quiet:
        return
    from flowmotion.core.kernels import compiled_before

    if compiled_before() is False:
        _err("note: the first run since flowmotion was installed or updated compiles its numerical kernels "
             "(numba, once: one to two minutes); the first pairs are slow")


def _what_was_written(exc: BaseException, out_dir) -> tuple[str, str]:
    """What an error's line says of the run's outputs: for a bug (`` (outputs so far in DIR)``)
    and for a signal (``; 120 frame pairs written to DIR``). The pairs are this run's (the
    exception says them: a run interrupted before its first pair with --overwrite has put the
    previous outputs back, and their summary.json counts the previous run's)."""
    if out_dir is None:
        return "", ""
    from flowmotion.pipeline import run_ending

    pairs, restored = run_ending(exc)
    if pairs is None:  # not told (the run had not opened its files, or ended again while closing them)
        try:
            summary = json.loads((Path(out_dir) / "summary.json").read_text())
            mine = summary.get("pid") == os.getpid()  # else a previous run's, the folder as it was
            pairs, restored = (int(summary.get("frames_processed", 0)), False) if mine else (0, True)
        except (OSError, ValueError, TypeError, AttributeError):
            return f" (outputs so far in {out_dir})", f"; outputs so far are in {out_dir}"
    if restored:
        kept = f"the previous outputs in {out_dir} are kept as they were"
        return f" (no frame pair written; {kept})", f"; 0 frame pairs written, {kept}"
    return f" (outputs so far in {out_dir})", f"; {_count(pairs, 'frame pair')} written to {out_dir}"


def _exit_for(exc: BaseException, verbose: bool, out_dir=None) -> None:
    """The one-line message and exit code of an error (flowmotion.errors types by their
    ``exit_code``; a path the OS refused by :func:`path_refused`; anything else is a bug, exit 1)."""
    from flowmotion.errors import FlowmotionError, Interrupted, Terminated

    where, so_far = _what_was_written(exc, out_dir)
    if isinstance(exc, Terminated):
        _fail(EXIT_TERMINATED, f"terminated (SIGTERM){so_far}")
    if isinstance(exc, (Interrupted, KeyboardInterrupt)):
        _fail(EXIT_INTERRUPTED, f"interrupted{so_far}")
    if isinstance(exc, FlowmotionError):
        _fail(exc.exit_code, str(exc), verbose)
    if isinstance(exc, MemoryError):
        _fail(EXIT_FAILURE, f"out of memory{where}; try --resize or fewer --jobs", verbose)
    refused = path_refused(exc)
    if refused is not None:
        _fail(refused[0], refused[1] + where, verbose)
    _fail(EXIT_FAILURE, f"{type(exc).__name__}: {exc}{where}; --verbose for details", verbose)


def _in_range(lo: Optional[float] = None, hi: Optional[float] = None, lo_open: bool = False):
    """A float option's check (a typer callback): finite and within ``lo`` .. ``hi`` (``lo_open``:
    above ``lo``), else one line naming the flag and exit 2, as the settings' checks say it
    (``--hfov must be a number in [1, 179], got nan``). typer's own min/max are not used: with
    click's ranges a NaN passed (every comparison is false) and reached the library, and with
    typer's pydantic ranges it was said as 'Input should be less than or equal to 179'."""
    if lo is not None and hi is not None:
        words = f"a number in {'(' if lo_open else '['}{lo:g}, {hi:g}]"
    elif lo is not None:
        words = f"a finite number {'>' if lo_open else '>='} {lo:g}"
    else:
        words = "a finite number"

    def check(param: typer.CallbackParam, value: Optional[float]) -> Optional[float]:
        if value is None:
            return value
        v = float(value)
        ok = math.isfinite(v) and (lo is None or (v > lo if lo_open else v >= lo)) and (hi is None or v <= hi)
        if not ok:
            flag = max(param.opts, key=len) if param.opts else f"--{param.name}"
            _fail(EXIT_USAGE, f"{flag} must be {words}, got {v!r}")
        return value

    return check


def _parse_size(text: Optional[str], name: str) -> Optional[tuple[int, int]]:
    if text is None:
        return None
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m:
        _fail(EXIT_USAGE, f"{name} must look like WIDTHxHEIGHT (e.g. 640x480), got {text!r}")
    w, h = int(m.group(1)), int(m.group(2))
    if not (8 <= w <= 16384 and 8 <= h <= 16384):
        _fail(EXIT_USAGE, f"{name} {w}x{h} is out of range: 8 to 16384 pixels a side")
    return w, h


def _given(ctx, name: str) -> bool:
    """Whether option ``name`` was given on the command line (not its default)."""
    return getattr(ctx.get_parameter_source(name), "name", "DEFAULT") != "DEFAULT"  # typer's own click


# The choices of the commands' own options (synth, camera formats), spelled out so that --help
# needs no numerics imported; tests/test_cli.py checks they are the library's. The run's
# settings' choices are flowmotion.config's (tests/test_config.py).
SCENE_NAMES = ("corridor", "pan", "fast_turn", "drone", "moving_object", "rotation_planes", "noise", "speed_change")
LENS_NAMES = ("pinhole", "fisheye")
CODEC_NAMES = ("ffv1", "vp9", "mjpg", "mp4v")
ORIENTATION_NAMES = setting("orientation").choices
GT_FORMAT_NAMES = setting("gt_format").choices
MATCH_NAMES = setting("gt_match").choices
GT_MATCH_HELP = setting("gt_match").help
GT_OFFSET_HELP = setting("gt_offset").help
GtFormatChoice = choices_enum("GtFormatChoice", GT_FORMAT_NAMES)
MatchChoice = choices_enum("MatchChoice", MATCH_NAMES)
SceneChoice = choices_enum("SceneChoice", SCENE_NAMES)
LensChoice = choices_enum("LensChoice", LENS_NAMES)
CodecChoice = choices_enum("CodecChoice", CODEC_NAMES)
OrientationChoice = choices_enum("OrientationChoice", ORIENTATION_NAMES)

CONTROL = CONTROL_PANEL


def _pinhole_view(fx: float, fy: Optional[float], width: int, height: int) -> None:
    """Refuse --fx (--fy) that make the processed frame's view wider than a pinhole's 179 deg
    (--hfov's range): fx of 0.001 px is no camera, and every pair would be nonsense."""
    from flowmotion.errors import OptionsError

    for flag, focal, size, side in (("--fx", fx, width, "wide"), ("--fy", fy if fy is not None else fx, height, "high")):
        view = math.degrees(2 * math.atan2(size / 2, focal))
        if view > 179:
            raise OptionsError(f"{flag} {focal:g} px on a frame {size} px {side} is a {view:.3f} deg field of view, "
                               f"wider than a pinhole camera's (at most 179 deg, as --hfov); the focal length is in "
                               f"pixels of the processed frame")


def _distortion_flag(dist: Optional[str]) -> Optional[list]:
    """``--dist``'s OpenCV coefficients (None when not given), refused in the flag's own words:
    comma-separated finite numbers, 4, 5, 8, 12 or 14 of them, each at most MAX_DISTORTION."""
    from flowmotion.errors import OptionsError
    from flowmotion.io.camera_model import MAX_DISTORTION, PINHOLE_DIST_SIZES

    if dist is None:
        return None
    sizes = ", ".join(map(str, PINHOLE_DIST_SIZES[:-1])) + f" or {PINHOLE_DIST_SIZES[-1]}"
    if not dist.strip():  # an unset shell variable: not 'no distortion' by accident
        raise OptionsError("--dist needs its coefficients (k1,k2,p1,p2[,k3,...]), got an empty value; leave the flag "
                           "out for none")
    try:
        if "_" in dist:  # float() takes 1_0 as 10: a typo, not a number
            raise ValueError(dist)
        coeffs = [float(v) for v in dist.split(",")]
    except ValueError:
        raise OptionsError(f"--dist must be comma-separated numbers (k1,k2,p1,p2[,k3,...]), got {dist!r}") from None
    if len(coeffs) not in PINHOLE_DIST_SIZES:
        raise OptionsError(f"--dist takes {sizes} OpenCV coefficients (k1,k2,p1,p2[,k3,...]), got {len(coeffs)}: "
                           f"{dist!r}")
    if not all(math.isfinite(c) and abs(c) <= MAX_DISTORTION for c in coeffs):
        raise OptionsError(f"--dist coefficients must be finite numbers of at most {MAX_DISTORTION:g} in size, "
                           f"got {dist!r}")
    return coeffs


def _needs_gt(ctx: typer.Context, gt, from_file=frozenset()) -> None:
    """--gt-match, --gt-offset and --gt-format say how to read a ground truth: without --gt they
    would be silently ignored (given as flags, or set by --config: ``from_file``)."""
    given = [name for name in ("gt_match", "gt_offset", "gt_format") if _given(ctx, name) or name in from_file]
    if given and gt is None:
        what = {"gt_match": "how the ground truth's poses are matched to the frames",
                "gt_offset": "how the ground truth's times are put on the frames' clock",
                "gt_format": "how the ground truth file is read"}[given[0]]
        named = flag_of(given[0]) if _given(ctx, given[0]) else f"{setting(given[0]).column} (--config)"
        _fail(EXIT_USAGE, f"{named} needs --gt (it says {what})")


def _setting_fields(settings: "RawSettings", given, rows_may_smooth: bool = False) -> dict:
    """RunOptions fields of the schema's options (flowmotion.config) and --config, converted; a
    value that cannot be (--resize 99x, a bad --config file, --smooth-lag without --smooth) is a
    usage error. ``rows_may_smooth`` (batch): the smoothing settings are checked against the
    manifest's rows instead (:func:`_check_smoothing_used`)."""
    from flowmotion.errors import OptionsError

    try:
        fields = settings.fields()
    except OptionsError as exc:
        _fail(EXIT_USAGE, str(exc))
    if not rows_may_smooth:
        _check_smoothing_used(settings, given, fields["smooth"])
    if settings.origin() is not None:
        fields["origin"] = settings.origin()
    for name in ("smooth_omega_noise", "smooth_heading_noise"):  # unset: the library's default
        if fields.get(name) is None:
            fields.pop(name, None)
    return fields


def _check_smoothing_used(settings: "RawSettings", given, smoothing: bool, manifest: bool = False) -> None:
    """--smooth-lag, --smooth-model and the noises mean nothing without smoothing: refused
    unless something smooths (--smooth, or in batch a manifest row's smooth)."""
    set_here = set(given) | settings.from_config
    needs_smooth = [name for name in ("smooth_lag", "smooth_model", "smooth_omega_noise", "smooth_heading_noise")
                    if name in set_here]
    if needs_smooth and not smoothing:
        name = needs_smooth[0]
        _fail(EXIT_USAGE, f"{flag_of(name) if name in given else name + ' (--config)'} needs --smooth"
              + (" (or a manifest row with smooth true)" if manifest else ""))


PROGRESS_EVERY_S = 5.0  # a progress line this often (and at the first pair) when stderr is not a terminal


def _progress_reporter(quiet: bool):
    """(context manager, callback(done, total)): a bar on a terminal, a line every few
    seconds otherwise (a log, CI), nothing with --quiet."""
    import contextlib
    import time as _time

    if quiet:
        return contextlib.nullcontext(), None
    t_begin = _time.perf_counter()
    if sys.stderr.isatty():
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        bar = Progress(TextColumn("frame pairs"), BarColumn(), MofNCompleteColumn(),
                       TextColumn("{task.fields[rate]:.1f} pairs/s"), TimeRemainingColumn(),
                       console=Console(stderr=True), transient=True)
        task = bar.add_task("run", total=None, rate=0.0)

        def on_terminal(done, total):
            elapsed = _time.perf_counter() - t_begin
            bar.update(task, completed=done, total=total, rate=done / elapsed if elapsed > 0 else 0.0)
        return bar, on_terminal
    last = [None]
    first = [0.0, 0]

    def in_log(done, total):
        now = _time.perf_counter()
        if not done or (last[0] is not None and now - last[0] < PROGRESS_EVERY_S):
            return  # the first pair at once (the run has started), then every PROGRESS_EVERY_S
        of = f"/{total}" if total else ""
        if last[0] is None:
            first[:] = [now, done]
            last[0] = now
            _err(f"{done}{of} frame pairs")
            return
        last[0] = now
        rate = (done - first[1]) / max(now - first[0], 1e-9)  # since the first pair: start-up excluded
        left = f", about {(total - done) / rate:.0f} s left" if total and rate > 0 and total >= done else ""
        _err(f"{done}{of} frame pairs, {rate:.1f} pairs/s{left}")
    return contextlib.nullcontext(), in_log


def _shell_quote(value) -> str:
    import shlex

    return shlex.quote(str(value))


def _say_estimated_camera(summary: dict) -> None:
    """The camera line of a ``--camera auto`` run (also of one that ended early)."""
    calibration = summary.get("camera", {}).get("calibration")
    if calibration and calibration.get("focal_px"):
        typer.echo(f"camera: f = {calibration['focal_px']:.1f} +- {calibration['focal_sigma_px']:.1f} px estimated from "
                   f"{_count(calibration['pairs_used'], 'frame pair')} in {calibration['seconds']:.1f} s (--camera auto)")


def _end_of_run(summary: dict, out_dir: Path, gt: Optional[Path], recording: bool) -> None:
    """What the run did, how right it is when the ground truth was given, what to run next."""
    _say_estimated_camera(summary)
    counts = ", ".join(f"{k} {v}" for k, v in sorted(summary["counts"].items(), key=lambda kv: -kv[1]))
    typer.echo(f"{_count(summary['frames_processed'], 'frame pair')} in {summary['wall_s']:.1f} s "
               f"({summary['pairs_per_s']:.1f} pairs/s): {counts}")
    acc = summary.get("accuracy")
    if acc:
        stride = int(summary.get("input", {}).get("stride", 1) or 1)
        per = "deg/frame" if stride == 1 else f"deg per pair of frames {stride} apart"
        typer.echo(f"against the ground truth: omega error median {acc['omega_error_median_deg_per_frame']:.4f} "
                   f"{per} ({acc['omega_error_median_deg_per_s']:.3f} deg/s) over {_count(acc['pairs_compared'], 'pair')}"
                   + (f", heading error median {acc['heading_error_median_deg']:.2f} deg"
                      if acc.get("heading_error_median_deg") == acc.get("heading_error_median_deg")
                      and acc.get("heading_error_median_deg") is not None else ""))
        smoothed = acc.get("smoothed")
        if smoothed:
            typer.echo(f"smoothed: omega error median {smoothed['omega_error_median_deg_per_frame']:.4f} {per} "
                       f"({smoothed['omega_error_median_deg_per_s']:.3f} deg/s)"
                       + (f", heading error median {smoothed['heading_error_median_deg']:.2f} deg"
                          if smoothed.get("heading_error_median_deg") is not None
                          and smoothed["heading_error_median_deg"] == smoothed["heading_error_median_deg"] else ""))
    written = [Path(path).name for path in summary.get("files", {}).values()]  # the sinks' own files, in order
    typer.echo(f"-> {out_dir}/ ({', '.join(written)})")
    typer.echo("next:")
    if recording:
        typer.echo(f"  rerun {_shell_quote(out_dir / 'recording.rrd')}")
    matched = summary.get("ground_truth", {})
    how = (f" --gt-match {matched['matched_by']}" if matched.get("matched_by")
           and summary.get("settings", {}).get("gt_match", "auto") != "auto" else "") \
        + (f" --gt-offset {matched['offset_s']!r}" if matched.get("offset_s") else "")
    how = (f" --gt-format {matched['format']}" if matched.get("format", "tum") != "tum" else "") + how
    if gt and not summary.get("accuracy"):  # it matched no pair: eval would refuse it the same way
        typer.echo(f"  flowmotion eval {_shell_quote(out_dir)} --gt GROUND_TRUTH (one that matches the frames' times)")
        return
    typer.echo(f"  flowmotion eval {_shell_quote(out_dir)}" + (f" --gt {_shell_quote(gt)}{how}" if gt else " --gt GROUND_TRUTH"))


@app.command()
@with_settings
def run(
    ctx: typer.Context,
    input: Annotated[Path, typer.Argument(metavar="INPUT", help="Video file, image folder or glob ('frames/*.png').", show_default=False)],
    camera: Annotated[Optional[str], typer.Option("--camera", "-c", metavar="FILE", rich_help_panel=CAMERA, help="Calibration: camera.json, OpenCV YAML/XML, Kalibr camchain, COLMAP cameras.txt, ROS camera_info (FILE#NAME: one camera of several; docs/cameras.md); auto: the focal length estimated from the clip (exit 6 where it is not observable; with --hfov that field of view instead, with a warning).")] = None,
    fx: Annotated[Optional[float], typer.Option(callback=_in_range(0, MAX_FOCAL_PX, lo_open=True), metavar="PX", rich_help_panel=CAMERA, help="Focal length x, pixels (instead of --camera).")] = None,
    fy: Annotated[Optional[float], typer.Option(callback=_in_range(0, MAX_FOCAL_PX, lo_open=True), metavar="PX", rich_help_panel=CAMERA, help="Focal length y, pixels (default: fx).")] = None,
    cx: Annotated[Optional[float], typer.Option(callback=_in_range(), metavar="PX", rich_help_panel=CAMERA, help="Principal point x, pixels (default: image centre).")] = None,
    cy: Annotated[Optional[float], typer.Option(callback=_in_range(), metavar="PX", rich_help_panel=CAMERA, help="Principal point y, pixels (default: image centre).")] = None,
    dist: Annotated[Optional[str], typer.Option(metavar="K1,K2,P1,P2[,K3..]", rich_help_panel=CAMERA, help="Distortion (OpenCV order), with --fx.")] = None,
    hfov: Annotated[float, typer.Option(callback=_in_range(1, 179), metavar="DEG", rich_help_panel=CAMERA, help="Horizontal field of view assumed without a camera (with --camera auto: where f is not observable); 1 to 179.")] = 60.0,
    timestamps: Annotated[Optional[Path], typer.Option(metavar="FILE", rich_help_panel=INPUT, help="One time (s) per input frame (last column); overrides the video's times and --fps.")] = None,
    mask: Annotated[Optional[list[Path]], typer.Option(metavar="IMAGE", rich_help_panel=ESTIMATION, help="Region mask (non-zero = inside); repeat for several; replaces the grid.")] = None,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", metavar="DIR", rich_help_panel=OUTPUTS, help="Output directory (default: INPUT-STEM.flowmotion).")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", rich_help_panel=OUTPUTS, help="Replace flowmotion's outputs in a non-empty output directory.", metavar="")] = False,
    gt: Annotated[Optional[Path], typer.Option(metavar="TUM", rich_help_panel=OUTPUTS, help="Ground-truth poses (TUM): accuracy at the end, ground truth in the recording; matched to frames by time (see --gt-match).")] = None,
    jobs: Annotated[Optional[int], typer.Option("--jobs", "-j", min=1, metavar="N", rich_help_panel=CONTROL, help="Frame pairs measured at once (default: every core); results do not depend on it.")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", rich_help_panel=CONTROL, help="Errors only: no progress, notices or summary.", metavar="")] = False,
    verbose: Annotated[int, typer.Option("--verbose", "-v", count=True, metavar="", rich_help_panel=CONTROL, help="-v: tracebacks on errors and FFmpeg's messages.")] = 0,
    settings: RawSettings = None,
    given: frozenset = frozenset(),
) -> None:
    """Estimate the camera's angular velocity and heading for every frame pair; write
    motion.csv, covariance.csv, trajectory.tum, regions.csv, recording.rrd and summary.json (docs/cli.md);
    with --smooth, smoothed columns and trajectory_smoothed.tum too."""
    from flowmotion.calibrate import AUTO_CAMERA
    from flowmotion.errors import CameraError, FlowmotionError, NotObservableError, OptionsError, SourceError
    from flowmotion.interrupts import stop_on_signals
    from flowmotion.io.camera import assumed_camera, camera_from_flags, load_camera
    from flowmotion.io.video import probe_source, read_timestamps
    from flowmotion.pipeline import RunOptions, validate_options
    from flowmotion.pipeline import run as run_pipeline

    fields = _setting_fields(settings, given)
    if camera is not None and not camera.strip():
        _fail(EXIT_USAGE, "--camera needs a calibration file or auto, got an empty value")
    auto = camera == AUTO_CAMERA  # the word itself: ./auto is a file
    flags = [name for name, value in (("--fx", fx), ("--fy", fy), ("--cx", cx), ("--cy", cy), ("--dist", dist))
             if value is not None]
    if camera is not None and flags:
        _fail(EXIT_USAGE, f"give --camera or --fx/--fy/--cx/--cy/--dist, not both ({', '.join(flags)} given)")
    if fx is None and flags:
        _fail(EXIT_USAGE, f"{', '.join(flags)} {'needs' if len(flags) == 1 else 'need'} --fx (the focal length in pixels)")
    if _given(ctx, "hfov") and ((camera is not None and not auto) or fx is not None):
        _fail(EXIT_USAGE, f"give {'--camera' if camera is not None else '--fx'} or --hfov (a field of view assumed "
                          f"without a calibration), not both")
    _needs_gt(ctx, gt, settings.from_config)
    out_dir = out or Path(f"{Path(str(input).rstrip('/*')).stem or 'input'}.flowmotion")
    resize_wh = fields["resize"]
    try:
        options = RunOptions(**fields, jobs=jobs, gt=str(gt) if gt else None, overwrite=overwrite)
        validate_options(options, flag_of)  # choices and ranges first: nothing is read for a typo
        coeffs = _distortion_flag(dist) if fx is not None else None
        info = probe_source(input, options.fps, options.orientation)
        if auto:
            cam = AUTO_CAMERA  # estimated by the run from the frames (flowmotion.calibrate)
        elif camera is not None:
            cam = load_camera(camera)
        elif fx is not None:
            _pinhole_view(fx, fy, info.width, info.height)
            try:
                cam = camera_from_flags(fx, fy, info.width / 2 - 0.5 if cx is None else cx,
                                        info.height / 2 - 0.5 if cy is None else cy, coeffs, info.width,
                                        info.height)
            except CameraError as exc:  # the values came from options: bad usage
                raise OptionsError(f"--fx/--fy/--cx/--cy: {str(exc).removeprefix('flags: ')}") from None
        else:
            cam = assumed_camera(info.width, info.height, hfov)
        options.timestamps = read_timestamps(timestamps) if timestamps else None
        if mask:
            import cv2

            masks = []
            for m in mask:
                img = cv2.imread(str(m), cv2.IMREAD_GRAYSCALE) if m.is_file() else None
                if img is None:
                    raise SourceError(f"cannot read mask {m} (an image: non-zero = inside)")
                size = resize_wh or (info.width, info.height)
                if (img.shape[1], img.shape[0]) != size:
                    if abs(img.shape[1] * size[1] - img.shape[0] * size[0]) > 0.01 * img.shape[1] * size[1]:
                        raise OptionsError(f"mask {m} is {img.shape[1]}x{img.shape[0]}, the processed frames "
                                           f"{size[0]}x{size[1]}: a mask must have their aspect ratio (masks are "
                                           f"in the processed frames' pixels, after --orientation and --resize)")
                    img = cv2.resize(img, size, interpolation=cv2.INTER_NEAREST)
                masks.append(img > 0)
            options.masks = masks
    except (FlowmotionError, KeyboardInterrupt) as exc:
        _exit_for(exc, verbose)
    # Notices (the assumed camera first among them) are said once, by the run, as they come.
    notices = (lambda msg: None) if quiet else (lambda msg: _err(f"warning: {msg}"))
    progress_cm, progress_cb = _progress_reporter(quiet)
    _say_if_compiling(quiet)
    if auto and not quiet:
        _err("--camera auto: estimating the focal length from the clip's point tracks...")
    try:
        with stop_on_signals(force_exit_after=SECOND_SIGNAL_GRACE_S):
            with progress_cm:
                try:
                    result = run_pipeline(input, out_dir, cam, options, progress=progress_cb, notice=notices)
                except NotObservableError as exc:
                    if not (auto and _given(ctx, "hfov")):
                        raise
                    from flowmotion.calibrate import fallback_camera

                    result = run_pipeline(input, out_dir, fallback_camera(info.width, info.height, hfov, exc.reason),
                                          options, progress=progress_cb, notice=notices)
    except BaseException as exc:  # noqa: BLE001 - every ending gets its line and exit code
        if isinstance(exc, (SystemExit, typer.Exit)):
            raise
        if auto and not quiet and _is_file(out_dir / "summary.json"):
            try:
                _say_estimated_camera(json.loads((out_dir / "summary.json").read_text()))
            except (OSError, ValueError):
                pass
        _exit_for(exc, verbose, out_dir if _is_file(out_dir / "summary.json") else None)
    if not quiet:
        _end_of_run(result.summary, Path(result.out_dir), gt, options.recording)


def _refused(address: str) -> None:
    """Raise ConnectionRefusedError at once when nothing listens at a tcp:// address (the
    Dask client would wait its whole timeout for it)."""
    import socket

    m = re.fullmatch(r"tcp://\[?([^\s/\]]+)\]?:(\d+)/?", address)
    if m is None:
        return
    try:
        socket.create_connection((m.group(1), int(m.group(2))), timeout=SCHEDULER_TIMEOUT_S).close()
    except ConnectionRefusedError:
        raise
    except OSError:
        pass  # unreachable or slow: the client's own timeout says so


def _missing_folders(path: Path) -> list:
    """``path`` and its parents that do not exist yet, ``path`` first (what a mkdir(parents=True) makes)."""
    missing = []
    while not path.exists() and not path.is_symlink() and path != path.parent:
        missing.append(path)
        path = path.parent
    return missing


def _remove_empty(folders: list) -> None:
    """Remove the folders a command made (``path`` first, then up) while they are empty: a
    command stopped before it wrote anything leaves nothing."""
    for folder in folders:
        try:
            folder.rmdir()
        except OSError:
            return


@contextmanager
def _signals_held_while_workers_start():
    """SIGINT and SIGTERM held, not lost, while the local cluster's worker processes start;
    yields the list of those that came (the caller acts on them once the workers are up). A
    signal the parent ignored stays ignored.

    SIGINT used to be ignored here so that the workers inherited it (see
    :func:`_workers_ignore_ctrl_c`, which does that now): a Ctrl-C in those 0.2-0.5 s was lost
    and the batch ran to its end (found by review)."""
    import signal

    came: list = []

    def hold(signum, frame):
        if signum not in came:
            came.append(signum)

    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    previous = {s: h for s, h in previous.items() if h is not signal.SIG_IGN}
    for sig in previous:
        signal.signal(sig, hold)
    try:
        yield came
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


@contextmanager
def _workers_ignore_ctrl_c():
    """Worker processes spawned in the block (multiprocessing's spawn: Dask's Nanny) start with
    SIGINT ignored from their first instruction: a terminal sends Ctrl-C to the whole process
    group, and it is the client's to act on (cancel, write, exit 130); workers that took it died
    with tracebacks while the client waited. They are started through a two-line sh wrapper that
    ignores SIGINT and executes this Python, so this process need not ignore it meanwhile."""
    import multiprocessing.spawn as spawn
    import shlex
    import shutil
    import tempfile

    python = os.fsdecode(spawn.get_executable())
    folder = Path(tempfile.mkdtemp(prefix="flowmotion-workers-"))
    wrapper = folder / "python"
    wrapper.write_text(f"#!/bin/sh\ntrap '' INT\nexec {shlex.quote(python)} \"$@\"\n")
    wrapper.chmod(0o700)
    spawn.set_executable(str(wrapper))
    try:
        yield
    finally:
        spawn.set_executable(python)
        shutil.rmtree(folder, ignore_errors=True)


@app.command()
@with_settings
def batch(
    ctx: typer.Context,
    inputs: Annotated[list[str], typer.Argument(metavar="INPUT...", help="Video files, image folders, globs or manifest CSVs (columns input, camera, gt, timestamps, and any setting by its option's name with underscores: fps, samples, no_recording, ...; docs/cli.md).", show_default=False)],
    out: Annotated[Path, typer.Option("--out", "-o", metavar="DIR", rich_help_panel=OUTPUTS, help="One run directory per input, and the batch's summary (JSON and CSV).")],
    camera: Annotated[Optional[str], typer.Option("--camera", "-c", metavar="FILE", rich_help_panel=CAMERA, help="Calibration for inputs without their own (else camera.json beside the input, else --hfov); auto: each input's focal length estimated from its clip (a manifest's camera column may say auto too).")] = None,
    hfov: Annotated[float, typer.Option(callback=_in_range(1, 179), metavar="DEG", rich_help_panel=CAMERA, help="Horizontal field of view assumed for inputs without a camera (and, given with --camera auto, where f is not observable); 1 to 179.")] = 60.0,
    workers: Annotated[Optional[int], typer.Option(min=1, metavar="N", rich_help_panel="Engine", help="Workers of the local Dask cluster (default: every core), one thread each.")] = None,
    scheduler: Annotated[Optional[str], typer.Option(metavar="tcp://HOST:PORT", rich_help_panel="Engine", help="A running Dask scheduler instead of a local cluster.")] = None,
    chunk_pairs: Annotated[Optional[int], typer.Option(min=1, metavar="N", rich_help_panel="Engine", help="Frame pairs per task (long inputs split into equal chunks); default: guided, long tasks first and short ones at the end, 10 to 100 pairs each.")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", rich_help_panel=OUTPUTS, help="Run again inputs whose run already completed.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", rich_help_panel=CONTROL, help="No progress lines (failures are still said).")] = False,
    verbose: Annotated[int, typer.Option("--verbose", "-v", count=True, metavar="", rich_help_panel=CONTROL, help="-v: tracebacks on errors and Dask's own messages.")] = 0,
    settings: RawSettings = None,
    given: frozenset = frozenset(),
) -> None:
    """Run many inputs on Dask distributed (a local cluster, or --scheduler): for each the run directory 'flowmotion run' would write, and batch_summary.json/.csv (docs/batch.md)."""
    import time as _time

    if not verbose:  # Dask's own warnings (cancelled tasks on Ctrl-C) are not the user's business
        os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "critical")  # e.g. a lost scheduler: said in one line
        import warnings

        # distributed's multi-line notice that the dashboard's port 8787 is taken (another port is used,
        # and the dashboard's address is printed)
        warnings.filterwarnings("ignore", message=".*[Pp]ort .* is already in use", category=UserWarning)
    try:
        from distributed import Client
    except ImportError:
        _fail(EXIT_USAGE, "batch needs Dask: pip install 'flowmotion[batch]'")
    if not verbose:  # also the loggers Dask's config gives levels of their own (distributed.client: a
        import logging  # lost scheduler's reconnection traceback); flowmotion says what matters in one line

        for name in [n for n in logging.root.manager.loggerDict if n == "distributed" or n.startswith("distributed.")]:
            logging.getLogger(name).setLevel(logging.CRITICAL)
    from flowmotion.batch import BatchSettings, check_items, collect_inputs, local_cluster, run_batch
    from flowmotion.errors import FlowmotionError
    from flowmotion.interrupts import stop_on_signals
    from flowmotion.parallel import default_jobs
    from flowmotion.pipeline import RunOptions, validate_options

    options = RunOptions(**_setting_fields(settings, given, rows_may_smooth=True))
    if scheduler and not re.fullmatch(r"(tcp|tls|inproc|ucx|ws|wss)://[^\s/]+:\d+/?", scheduler):
        _fail(EXIT_USAGE, f"--scheduler must look like tcp://HOST:PORT, got {scheduler!r}")
    if scheduler and workers is not None:
        _fail(EXIT_USAGE, "give --workers (a local cluster) or --scheduler (a running one), not both")
    holding = ExitStack()  # SIGINT/SIGTERM held while the output folder is made and the workers start
    try:
        validate_options(options, flag_of)
        if camera is not None and not camera.strip():
            _fail(EXIT_USAGE, "--camera needs a calibration file or auto, got an empty value")
        items = collect_inputs(inputs, str(camera) if camera else None,
                               notice=None if quiet else (lambda m: _err(f"warning: {m}")), out_dir=out,
                               options=options)
        _check_smoothing_used(settings, given, options.smooth or any(i.settings.get("smooth") for i in items),
                              manifest=True)
        check_items(items, options)  # a manifest's rows with the batch's settings: refused before any work
        if out.exists() and not out.is_dir():
            _fail(EXIT_OUTPUT, f"output path {out} exists and is not a directory")
        made = _missing_folders(out)  # removed again if the batch is stopped before it writes anything
        # SIGINT/SIGTERM held from here until the workers are up, and taken then: a stop between the
        # folder's making and the cluster's start left it behind (seen by the test under load)
        came = holding.enter_context(_signals_held_while_workers_start())
        out.mkdir(parents=True, exist_ok=True)
    except (FlowmotionError, KeyboardInterrupt) as exc:
        _exit_for(exc, verbose)
    except OSError as exc:  # a path refused (an input's by collect_inputs, or --out's), or the output folder's
        if path_refused(exc) is not None:
            _exit_for(exc, verbose)
        _fail(EXIT_OUTPUT, f"cannot write to {out}: {exc.strerror or exc}")
    if not items:
        holding.close()
        _remove_empty(made)
        _fail(EXIT_USAGE, "no inputs")
    cluster = None
    cleanup = ExitStack()
    cores = default_jobs()
    if workers is not None and workers > cores and not quiet:
        _err(f"warning: --workers {workers} on {cores} cores: the workers share them, which is slower "
             f"than --workers {cores}")
    try:
        if scheduler:
            _refused(scheduler)
            client = Client(scheduler, timeout=SCHEDULER_TIMEOUT_S)
        else:
            cleanup.enter_context(_workers_ignore_ctrl_c())  # for the cluster's life (a restarted worker too)
            cluster = local_cluster(workers or cores)
            client = Client(cluster)
    except (OSError, TimeoutError, ValueError) as exc:
        holding.close()
        cleanup.close()
        _remove_empty(made)
        _fail(EXIT_INPUT, f"cannot reach the Dask scheduler {scheduler}: {exc}", verbose)
    holding.close()  # the handlers as before; what came meanwhile is taken now
    if came:  # a stop asked for while the folder was made and the workers started: nothing written
        import signal

        client.close()
        if cluster is not None:
            cluster.close()
        cleanup.close()
        _remove_empty(made)
        terminated = signal.SIGTERM in came
        _fail(EXIT_TERMINATED if terminated else EXIT_INTERRUPTED,
              f"{'terminated (SIGTERM)' if terminated else 'interrupted (SIGINT)'} while the workers "
              f"started: nothing written")
    if not quiet:
        threads = sum(client.nthreads().values())
        _err(f"{_count(len(items), 'input')} on {_count(threads, 'worker thread')}; dashboard: {client.dashboard_link}")
    last = [0.0]
    counters: dict = {}  # the newest counters, also those not printed (for the line on interruption)

    def progress(c):
        counters.update(c)
        now = _time.perf_counter()
        if quiet or now - last[0] < 2.0:
            return
        last[0] = now
        rate = c["pairs_done"] / max(now - c["started"], 1e-9)
        _err(f"inputs {c['inputs_done'] + c['skipped'] + c['failed']}/{c['inputs']} "
             f"(failed {c['failed']}, skipped {c['skipped']}), pairs {c['pairs_done']}/{c['pairs_total']}, "
             f"{rate:.1f} pairs/s" + (f", now {c['current']}" if c.get("current") else ""))

    _say_if_compiling(quiet)
    try:
        with stop_on_signals(force_exit_after=SECOND_SIGNAL_GRACE_S):
            execution = BatchSettings(chunk_pairs=chunk_pairs, overwrite=overwrite, hfov=hfov,
                                      auto_fallback_hfov=hfov if _given(ctx, "hfov") else None)
            res = run_batch(items, out, client, options, execution, progress=progress, notice=None if quiet else _err)
    except KeyboardInterrupt as exc:
        code = getattr(exc, "exit_code", EXIT_INTERRUPTED)
        done = (f" after {counters['pairs_done']}/{counters['pairs_total']} pairs" if counters else "")
        kept = (f"; finished runs and batch_summary.json (what each input's folder holds) are in {out}: run the "
                f"same batch again to go on (completed inputs are skipped)" if (out / "batch_summary.json").is_file()
                else " while the inputs were planned (their cameras estimated): nothing written")
        _remove_empty(made)
        _fail(code, f"{'terminated' if code == EXIT_TERMINATED else 'interrupted'}{done}{kept}")
    except FlowmotionError as exc:
        _exit_for(exc, verbose)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
        cleanup.close()
    for r in res.rows:  # failures are said even with --quiet
        if r["status"] in ("failed", "truncated") and quiet:
            _err(f"{r['name']}: {r['status']}: {r['message']}")
    if not quiet:
        typer.echo(f"{'input':24s} {'status':11s} {'pairs':>6s} {'pairs/s':>8s} {'omega err deg/frame':>20s}")
        for r in res.rows:
            err = r["omega_error_median_deg_per_frame"]
            rate = r["pairs_per_s"]  # NaN: skipped, nothing measured by this batch
            typer.echo(f"{r['name'][:24]:24s} {r['status']:11s} {r['pairs']:6d} "
                       f"{'' if rate != rate else f'{rate:.1f}':>8s} "
                       f"{'' if err != err else f'{err:.4f}':>20s}")
        typer.echo(f"-> {res.files['json']}")
    if any(r["status"] == "failed" for r in res.rows):
        raise typer.Exit(code=EXIT_FAILURE)
    if any(r["status"] == "truncated" for r in res.rows):
        raise typer.Exit(code=EXIT_TRUNCATED)


@app.command()
def synth(
    scene: Annotated[SceneChoice, typer.Argument(metavar="SCENE", help=one_of("The world and camera path (flowmotion.synth).", SCENE_NAMES), show_default=False)],
    out: Annotated[Path, typer.Option("--out", "-o", metavar="DIR", help="Output directory: the video, groundtruth.tum and camera.json.")],
    frames: Annotated[int, typer.Option(min=2, metavar="N", help="Number of frames.")] = 60,
    size: Annotated[str, typer.Option(metavar="WxH", help="Frame size.")] = "320x240",
    fps: Annotated[float, typer.Option(callback=_in_range(1), metavar="HZ", help="Frame rate; at least 1.")] = 30.0,
    hfov: Annotated[float, typer.Option(callback=_in_range(10, 170), metavar="DEG", help="Horizontal field of view; 10 to 170.")] = 70.0,
    lens: Annotated[LensChoice, typer.Option(metavar="LENS", help=one_of("fisheye: Kannala-Brandt k1..k4 (cv2.fisheye); camera.json says which.", LENS_NAMES))] = LensChoice.pinhole,
    supersample: Annotated[Optional[int], typer.Option(min=1, max=8, metavar="N", help="Antialiasing: NxN rays per pixel, averaged (default: 3 for rotation_planes, 1 for the others).")] = None,
    codec: Annotated[CodecChoice, typer.Option(metavar="CODEC", help=one_of("ffv1 (.mkv, lossless), vp9 (.mp4, small), mjpg (.avi), mp4v (.mp4, MPEG-4).", CODEC_NAMES))] = CodecChoice.ffv1,
    drop_every: Annotated[int, typer.Option(min=0, metavar="N", help="Drop every n-th frame: a variable frame rate, each frame with its own container time (needs the 'footage' extra, PyAV).")] = 0,
    rotate: Annotated[int, typer.Option(metavar="DEG", help="Display rotation tag of the MP4 (0, 90, 180, 270 degrees), as phones store portrait video; the frames stay as rendered.")] = 0,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Write into a non-empty directory.", metavar="")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", metavar="", help="Say nothing on success.")] = False,
) -> None:
    """Render a textured piecewise-planar world with a known camera path: video, groundtruth.tum, camera.json."""
    from flowmotion.errors import FlowmotionError
    from flowmotion.synth import CODECS, render_scene, write_scene

    scene, lens, codec = scene.value, lens.value, codec.value
    if rotate not in (0, 90, 180, 270):
        _fail(EXIT_USAGE, f"--rotate must be 0, 90, 180 or 270, got {rotate}")
    if rotate and CODECS[codec][0] != ".mp4":
        _fail(EXIT_USAGE, "--rotate needs an MP4 codec: --codec mp4v or vp9")
    if drop_every == 1:
        _fail(EXIT_USAGE, "--drop-every must be at least 2 (0: keep every frame)")
    if out.exists() and not out.is_dir():
        _fail(EXIT_OUTPUT, f"output path {out} exists and is not a directory")
    if out.exists() and any(out.iterdir()) and not overwrite:
        _fail(EXIT_OUTPUT, f"output directory {out} is not empty (use --overwrite)")
    w, h = _parse_size(size, "--size")
    if w < 32 or h < 32 or w > 8192 or h > 8192:
        _fail(EXIT_USAGE, f"--size must be between 32x32 and 8192x8192, got {size}")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".flowmotion-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        _fail(EXIT_OUTPUT, f"cannot write to {out}: {exc.strerror or exc}")
    try:
        clip = render_scene(scene, n_frames=frames, size=(w, h), fps=fps, hfov_deg=hfov, lens=lens,
                             supersample=supersample)
        paths = write_scene(clip, out, codec=codec, drop_every=drop_every, rotation_tag_deg=rotate)
    except (KeyboardInterrupt, FlowmotionError) as exc:
        _exit_for(exc, False)
    except OSError as exc:
        _fail(EXIT_OUTPUT, f"cannot write to {out}: {exc.strerror or exc}")
    except RuntimeError as exc:
        _fail(EXIT_FAILURE, str(exc))
    if not quiet:
        typer.echo(f"{scene}: {frames} frames {w}x{h} -> {paths['video']}")
        typer.echo(f"next:\n  flowmotion run {_shell_quote(paths['video'])} --camera {_shell_quote(paths['camera'])} "
                   f"--gt {_shell_quote(paths['groundtruth'])}")


@app.command()
def info(
    input: Annotated[Path, typer.Argument(metavar="INPUT", help="Video file, image folder or glob.", show_default=False)],
    fps: Annotated[Optional[float], typer.Option(callback=_in_range(0, 100000, lo_open=True), metavar="HZ", help="Frame rate for image sequences.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Machine-readable output.", metavar="")] = False,
) -> None:
    """What flowmotion sees in a video or image sequence: size, frame rate, frames, codec, rotation tag, time source."""
    from flowmotion.errors import FlowmotionError
    from flowmotion.io.video import probe_source

    try:
        meta = probe_source(input, fps)
    except FlowmotionError as exc:
        _exit_for(exc, False)
    data = meta.to_dict()
    if as_json:
        typer.echo(json.dumps(data))
        return
    for key in ("path", "kind", "width", "height", "fps", "n_frames", "codec", "duration", "rotation_tag_deg",
                "time_source"):
        typer.echo(f"{key:16s} {data[key]}")


CAMERA_FORMATS = ("json", "opencv", "kalibr", "colmap", "ros")


def _write_new_file(out: Path, text: str, verbose: bool) -> None:
    """Write ``text`` into a file that must not exist yet (exit 4 if it does or cannot be written)."""
    from flowmotion.errors import FlowmotionError
    from flowmotion.io.writers import create_new

    if out.exists() or out.is_symlink():
        _fail(EXIT_OUTPUT, f"{out} exists; choose another name or remove it")
    try:
        with create_new(out) as fh:
            fh.write(text)
    except FlowmotionError as exc:
        _exit_for(exc, verbose)
    except OSError as exc:
        _fail(EXIT_OUTPUT, f"cannot write {out}: {exc.strerror or exc}", verbose)


@app.command("calibrate")
def calibrate(
    input: Annotated[str, typer.Argument(metavar="INPUT", help="Video file, image folder or glob.", show_default=False)],
    out: Annotated[Optional[Path], typer.Option("--out", "-o", metavar="FILE", help="Write the camera to this file (refused if it exists) instead of stdout.")] = None,
    to: Annotated[str, typer.Option("--to", metavar="FORMAT", help="Format written: " + ", ".join(CAMERA_FORMATS) + " (camera.json also carries f_sigma_px, which readers ignore).")] = "json",
    fps: Annotated[Optional[float], typer.Option(callback=_in_range(0.001, 100000), metavar="HZ", help="Frame rate written into camera.json (default: a video's own; an image sequence has none); 0.001 to 100000.")] = None,
    start: Annotated[int, typer.Option(min=0, metavar="N", help="First frame (input numbering).")] = 0,
    end: Annotated[Optional[int], typer.Option(min=1, metavar="N", help="Stop before this frame.")] = None,
    orientation: Annotated[OrientationChoice, typer.Option(metavar="SIDE", help=one_of("sensor: frames as stored; display: turned as the video's rotation tag says (the camera of those frames).", ORIENTATION_NAMES))] = OrientationChoice.sensor,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", metavar="", help="Write the camera, print nothing else.")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Tracebacks on errors.", metavar="")] = False,
) -> None:
    """Estimate the camera from the clip itself (the focal length, fx = fy; the principal point at
    the image centre; no distortion) and write it (docs/cameras.md, "--camera auto"). Exit 6,
    and no file, where the clip does not determine it."""
    from flowmotion.calibrate import auto_camera, required_camera
    from flowmotion.errors import OptionsError
    from flowmotion.io import calibration_formats as formats

    if to not in CAMERA_FORMATS:
        _fail(EXIT_USAGE, f"--to must be one of {', '.join(CAMERA_FORMATS)}, got {to!r}")
    if out is not None and (out.exists() or out.is_symlink()):
        _fail(EXIT_OUTPUT, f"{out} exists; choose another name or remove it")
    if out is not None and not out.absolute().parent.is_dir():  # said before the estimate, not after it
        _fail(EXIT_OUTPUT, f"cannot write {out}: {out.absolute().parent} is not a folder")
    from flowmotion.interrupts import raise_if_stopped, stop_on_signals

    try:
        if end is not None and end <= start:
            raise OptionsError(f"--end ({end}) must be after --start ({start})")
        with stop_on_signals(force_exit_after=SECOND_SIGNAL_GRACE_S):  # Ctrl-C: exit 130 and no file
            estimate = auto_camera(input, fps=fps, start=start, end=end, orientation=orientation.value)
            raise_if_stopped()  # a signal during the fit
        cam = required_camera(estimate, input)
        if fps is not None:
            from dataclasses import replace

            cam = replace(cam, fps=float(fps))
        writer = {"json": formats.to_json, "opencv": formats.to_opencv_yaml, "kalibr": formats.to_kalibr,
                  "colmap": formats.to_colmap, "ros": formats.to_ros}[to]
        text = writer(cam)
    except BaseException as exc:  # noqa: BLE001 - every ending gets its line and exit code
        if isinstance(exc, (SystemExit, typer.Exit)):
            raise
        _exit_for(exc, verbose)
    focal = estimate.focal
    if not quiet:
        hfov = 2 * math.degrees(math.atan(0.5 * cam.width / focal.focal_px))
        _err(f"f = {focal.focal_px:.1f} +- {focal.sigma_px:.1f} px ({100 * focal.sigma_px / focal.focal_px:.1f} %; "
             f"horizontal field of view {hfov:.1f} deg) from {_count(focal.n_informative, 'frame pair')} of "
             f"{focal.n_pairs} ({focal.n_points} points, {estimate.frames} frames read, {estimate.seconds:.1f} s)"
             + ("; weakly constrained" if focal.weak else ""))
    import signal

    with stop_on_signals():  # once the estimate is made, a signal does not cut the file it is written to
        if out is None:
            _echo_or_fail(text.rstrip("\n"), verbose)
        else:
            _write_new_file(out, text, verbose)
    if OWN_PROCESS:  # the camera is written: the command has succeeded, a signal now changes nothing
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)


def _echo_or_fail(text: str, verbose: bool) -> None:
    """Print to standard output; a full or closed one is an output error (exit 4), not a read."""
    try:
        typer.echo(text)
        sys.stdout.flush()
    except (OSError, ValueError) as exc:
        _fail(EXIT_OUTPUT, f"cannot write to standard output: {getattr(exc, 'strerror', None) or exc}", verbose)


@app.command("camera")
def camera_(
    path: Annotated[str, typer.Argument(metavar="FILE", show_default=False, help="Calibration file (FILE#NAME for one camera of several): camera.json, OpenCV YAML/XML, Kalibr camchain, COLMAP cameras.txt, ROS camera_info.")],
    to: Annotated[str, typer.Option("--to", metavar="FORMAT", help="Format written: " + ", ".join(CAMERA_FORMATS) + ".")] = "json",
    out: Annotated[Optional[Path], typer.Option("--out", "-o", metavar="FILE", help="Write to this file (refused if it exists) instead of stdout.")] = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Tracebacks on errors.", metavar="")] = False,
) -> None:
    """Read a calibration as flowmotion reads it and write it in any supported format
    (docs/cameras.md): a check of what --camera will use, and a converter."""
    from flowmotion.errors import FlowmotionError
    from flowmotion.io import calibration_formats as formats
    from flowmotion.io.camera import load_camera

    if to not in CAMERA_FORMATS:
        _fail(EXIT_USAGE, f"--to must be one of {', '.join(CAMERA_FORMATS)}, got {to!r}")
    try:
        cam = load_camera(path)
        writer = {"json": formats.to_json, "opencv": formats.to_opencv_yaml, "kalibr": formats.to_kalibr,
                  "colmap": formats.to_colmap, "ros": formats.to_ros}[to]
        text = writer(cam)
    except FlowmotionError as exc:
        _exit_for(exc, verbose)
    if cam.fps is not None and to != "json":  # only camera.json carries a frame rate
        _err(f"warning: the camera's fps ({cam.fps:g} Hz) is dropped: {to} files have no frame rate")
    if out is None:
        _echo_or_fail(text.rstrip("\n"), verbose)
        return
    _write_new_file(out, text, verbose)


@app.command("eval")
def eval_(
    ctx: typer.Context,
    run_dir: Annotated[Path, typer.Argument(metavar="RUN_DIR", help="A flowmotion run directory (with motion.csv).", show_default=False)],
    gt: Annotated[Optional[Path], typer.Option(metavar="FILE", help="Ground-truth trajectory.")] = None,
    gt_format: Annotated[GtFormatChoice, typer.Option(metavar="FORMAT", help=one_of("Format of --gt.", GT_FORMAT_NAMES))] = GtFormatChoice.tum,
    gyro: Annotated[Optional[Path], typer.Option(metavar="CSV", help="Gyroscope CSV: t, wx, wy, wz (s, rad/s).")] = None,
    gyro_axes: Annotated[str, typer.Option(metavar="AXES", help="'auto' or camera-from-gyro axes like 'x,-y,-z'.")] = "auto",
    gyro_offset: Annotated[str, typer.Option(metavar="S", help="'auto' or seconds (gyro time = camera time - offset).")] = "auto",
    gyro_bias: Annotated[str, typer.Option(metavar="B", help="'none' (measured and reported, not removed), 'auto' (the measured constant bias subtracted from the gyroscope) or 'bx,by,bz' (rad/s, camera axes).")] = "none",
    match: Annotated[MatchChoice, typer.Option("--gt-match", "--match", metavar="BY", help=one_of(GT_MATCH_HELP + " The rule run --gt follows.", MATCH_NAMES))] = MatchChoice.auto,
    gt_offset: Annotated[float, typer.Option(metavar="S", help=GT_OFFSET_HELP)] = 0.0,
    tolerance: Annotated[float, typer.Option(callback=_in_range(0), metavar="S", help="Timestamp matching tolerance (s, at least 0).")] = 0.02,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", metavar="", help="Write the files; print only the warnings (the numbers may be wrong).")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", metavar="", help="Tracebacks on errors.")] = False,
) -> None:
    """Compare a run with ground truth and/or a gyroscope: eval.json, eval.md and plots in RUN_DIR."""
    from flowmotion.errors import FlowmotionError
    from flowmotion.evaluate import GroundTruthReference, GyroReference, evaluate_run
    from flowmotion.io.groundtruth import GT_OFFSET_MAX_S

    gt_format, match = gt_format.value, match.value
    if not (math.isfinite(gt_offset) and abs(gt_offset) <= GT_OFFSET_MAX_S):
        _fail(EXIT_USAGE, f"--gt-offset must be a finite number of seconds within +-{GT_OFFSET_MAX_S:g}, got {gt_offset!r}")
    offset = gyro_offset
    if gyro_offset != "auto":
        try:
            offset = float(gyro_offset)
            if not math.isfinite(offset):
                raise ValueError(gyro_offset)
        except ValueError:
            _fail(EXIT_USAGE, f"--gyro-offset must be 'auto' or seconds, got {gyro_offset!r}")
    bias = gyro_bias
    if gyro_bias not in ("none", "auto"):
        try:
            bias = [float(x) for x in gyro_bias.split(",")]
        except ValueError:
            bias = []
        if len(bias) != 3 or not all(math.isfinite(b) for b in bias):
            _fail(EXIT_USAGE, f"--gyro-bias must be 'none', 'auto' or three numbers bx,by,bz (rad/s), got {gyro_bias!r}")
    for name in ("gyro_bias", "gyro_offset", "gyro_axes"):  # they say how to read a gyroscope log
        if gyro is None and _given(ctx, name):
            _fail(EXIT_USAGE, f"--{name.replace('_', '-')} needs --gyro")
    if not math.isfinite(tolerance):
        _fail(EXIT_USAGE, f"--tolerance must be a finite number of seconds, got {tolerance}")
    try:
        reference = GroundTruthReference(str(gt), gt_format, match, tolerance, gt_offset) if gt else None
        gyroscope = GyroReference(str(gyro), gyro_axes, offset, bias) if gyro else None
        res = evaluate_run(run_dir, gt=reference, gyro=gyroscope)
    except (FlowmotionError, KeyboardInterrupt) as exc:
        _exit_for(exc, verbose)
    for message in res.get("warnings", []):  # said even with --quiet: the numbers may be wrong
        _err(f"warning: {message}")
    if not quiet:
        from flowmotion.evaluate import scale_summary, statistics_table

        typer.echo(statistics_table(res))
        if scale_summary(res):
            typer.echo(scale_summary(res))
        from flowmotion.evaluate import EVAL_OUTPUTS

        typer.echo(f"-> {run_dir / EVAL_OUTPUTS[1]}, " + ", ".join(n for n in EVAL_OUTPUTS if n != EVAL_OUTPUTS[1]))


@app.command()
def version(
    as_json: Annotated[bool, typer.Option("--json", help="Print machine-readable JSON.", metavar="")] = False,
) -> None:
    """Print flowmotion's version and the versions of its dependencies."""
    from flowmotion_cli.versions import version_text

    typer.echo(version_text(as_json))


def _print_version(value: bool) -> None:
    if value:
        from flowmotion_cli.versions import short_version

        typer.echo(short_version())
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[bool, typer.Option("--version", callback=_print_version, is_eager=True,
                                          help="Print the version and exit.")] = False,
) -> None:
    """flowmotion: camera angular velocity and heading from video (docs/cli.md)."""


if __name__ == "__main__":  # pragma: no cover
    from flowmotion_cli.launch import entry

    entry()
