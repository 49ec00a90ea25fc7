"""Many inputs, long ones split into chunks of pairs, measured on Dask distributed.

``flowmotion batch`` (and :func:`run_batch`) writes, for every input, the run directory
``flowmotion run`` would write: pair measurements are pure (:mod:`flowmotion.measure`), so
chunks of pairs are measured on the workers in any order, and the client tracks and writes
each input's chunks in frame order with the same tracker and writers as :func:`flowmotion.run`
(:func:`flowmotion.pipeline.write_run`): the rows are identical, however the work was split.

Workers read the inputs themselves (``open_source`` at the chunk's first frame): every path
must mean the same file on the client and on every worker (a shared or replicated file
system). Only the client writes files, so a worker that dies mid-task loses nothing: Dask
runs its tasks again elsewhere, and no row is written twice or half.

Dask and distributed are an optional extra: ``pip install "flowmotion[batch]"``.
"""

from __future__ import annotations

import csv
import glob
import io
import itertools
import json
import math
import os
import re
import time
from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterator, Optional

from .calibrate import AUTO_CAMERA, FALLBACK_NOTE, fallback_camera
from .config import SETTINGS, flag_of, manifest_columns, parse_text
from .io.camera import assumed_camera, load_camera
from .errors import (EngineError, FlowmotionError, GroundTruthError, Interrupted, NotObservableError, OptionsError,
                     OutputExistsError, Terminated, TruncatedInputError)
from .core._checks import check_bool, check_integer, check_real
from .core._moved import into, moved_keywords
from .interrupts import raise_if_stopped
from .io.video import IMAGE_SUFFIXES, Frame, SourceError, SourceSpec, frame_pairs, probe_source, read_timestamps
from .io.writers import write_json_atomic, write_text_atomic
from .measure import MeasureSettings, measure_pair

__all__ = ["BatchItem", "BatchSettings", "DEFAULT_BATCH", "ChunkResult", "collect_inputs", "read_manifest", "check_items", "measure_chunk", "run_batch",
           "BatchResult", "DEFAULT_CHUNK_PAIRS", "guided_chunks", "decode_threads", "local_cluster",
           "WORKER_CONFIG", "MANIFEST_COLUMNS", "INPUT_COLUMNS", "VIDEO_SUFFIXES"]

WAIT_STEP_S = 0.5  # a chunk's result is waited for in steps this long (a stop request is seen within one)
NO_WORKERS_TIMEOUT_S = 60.0  # a cluster without any worker this long stops the batch (EngineError)
DEFAULT_CHUNK_PAIRS = 100  # at most, with the automatic (guided) chunk sizes
MIN_CHUNK_PAIRS = 10  # at least, with the automatic chunk sizes (the input's own pairs permitting)
WINDOW_PAIRS_PER_THREAD = 3 * DEFAULT_CHUNK_PAIRS  # pairs held per worker thread (3 of the largest automatic chunks)
CHUNK_RETRIES = 1  # a chunk that raises is run once more before its input fails
VIDEO_SUFFIXES = (".mp4", ".mkv", ".avi", ".mov", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv")
# A manifest's columns: what is per input, then every setting of a run (flowmotion.config), by
# its flag's name with underscores (samples, no_recording, ...).
INPUT_COLUMNS = ("input", "camera", "gt", "timestamps")
MANIFEST_COLUMNS = INPUT_COLUMNS + manifest_columns()
_SETTING_OF_COLUMN = {s.column: s for s in SETTINGS if s.column in MANIFEST_COLUMNS}


@dataclass(frozen=True)
class BatchItem:
    """One input of a batch.

    Attributes
    ----------
    name : str
        Its run directory under the batch's output directory (unique in the batch).
    input : str
        Video file, image folder or glob.
    camera, gt, timestamps : str or None
        Camera file; TUM ground truth (matched by time, ``gt_match``); a file of frame times (s).
    settings : dict
        RunOptions fields this input sets over the batch's (a manifest's setting columns:
        ``fps``, ``orientation``, ``samples``, ... every setting of :mod:`flowmotion.config`).
    origin : str
        The manifest row that named it (``"inputs.csv, line 3"``), for messages; "" otherwise.
    gt_found : bool
        ``gt`` was found beside the input (``groundtruth.tum``), not named: one that cannot be
        matched to the frames is left out with a notice instead of failing the input.
    """

    name: str
    input: str
    camera: Optional[str] = None
    gt: Optional[str] = None
    timestamps: Optional[str] = None
    settings: dict = field(default_factory=dict)
    gt_found: bool = False  # gt is a groundtruth.tum found beside the input, not named by a manifest
    origin: str = ""  # where the input was named: "inputs.csv, line 3" (a manifest's row), else ""


@dataclass
class ChunkResult:
    """What a worker returns for pairs ``[first_pair, end_pair)`` of an input."""

    first: Optional[Frame]  # the input's first frame (chunk 0 only)
    measurements: list = field(default_factory=list)
    seconds: float = 0.0  # the chunk's time on its worker (opening the input, decoding, measuring)
    truncated: Optional[str] = None  # the input ended inside this chunk: the message (pairs before are here)


def _is_image(path: str) -> bool:
    return Path(path).suffix.lower() in IMAGE_SUFFIXES


def _is_video(path: str) -> bool:
    return Path(path).suffix.lower() in VIDEO_SUFFIXES


def read_manifest(path) -> list[dict]:
    """Rows of a manifest CSV: ``input`` (required), ``camera``, ``gt``, ``timestamps``
    (optional), and any setting of a run by its column (:func:`flowmotion.config.manifest_columns`:
    ``fps``, ``speed``, ``orientation``, ``samples``, ``threshold_px``, ``no_recording``, ...;
    a row's empty cell: the batch's value). Any other column is refused (a typo must not fall
    back to a default). Relative paths are relative to the manifest's folder; ``camera`` may
    be ``auto`` (the focal length estimated from the clip). Each row: the per-input columns
    it gives, and ``settings`` (RunOptions fields, parsed and checked as the command line's)."""
    path = Path(path)
    try:  # utf-8-sig: spreadsheets' "CSV UTF-8" starts with a byte-order mark
        reader = csv.DictReader(path.read_text(encoding="utf-8-sig").splitlines())
        header = [c.strip() for c in (reader.fieldnames or [])]
        rows = [(reader.line_num, row) for row in reader]  # the line each row ends on (blank lines are skipped)
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise SourceError(f"{path}: not a readable manifest CSV ({exc})") from None
    if "input" not in header:
        raise SourceError(f"{path}: a manifest needs a header with an 'input' column "
                          f"(and optionally {', '.join(MANIFEST_COLUMNS[1:])})")
    unknown = [c for c in header if c not in MANIFEST_COLUMNS]
    if unknown:
        raise SourceError(f"{path}: unknown column {unknown[0]!r} (the columns are {', '.join(MANIFEST_COLUMNS)})")
    twice = [c for c in header if c and header.count(c) > 1]
    if twice:
        raise SourceError(f"{path}: the column {twice[0]!r} is in the header twice (which one would count?)")
    if not rows:
        raise SourceError(f"{path}: the manifest has a header but no inputs")
    out = []
    for k, row in rows:
        row = {(c.strip() if isinstance(c, str) else c): v for c, v in row.items()}
        if row.get(None):  # DictReader's key for the fields beyond the header
            raise SourceError(f"{path}, line {k}: {len(header) + len(row[None])} fields, the header has "
                              f"{len(header)}")
        entry, settings = {}, {}
        for col in MANIFEST_COLUMNS:
            value = (row.get(col) or "").strip()
            if not value:
                continue
            if col in _SETTING_OF_COLUMN:
                s = _SETTING_OF_COLUMN[col]
                try:
                    settings[s.name] = parse_text(s, value)
                except OptionsError as exc:
                    raise SourceError(f"{path}, line {k}: {exc}") from None
            elif col == "camera" and value == AUTO_CAMERA:  # estimated from the clip (--camera auto)
                entry[col] = value
            else:
                p = Path(value)
                entry[col] = str(p if p.is_absolute() else path.parent / p)
        if "input" not in entry:
            raise SourceError(f"{path}, line {k}: no input")
        if settings:
            entry["settings"] = settings
        entry["origin"] = f"{path}, line {k}"
        out.append(entry)
    return out


def _glob_folder(pattern: str) -> str:
    """The folder of a glob: its path up to the first component with a pattern in it."""
    parts = Path(pattern).parts
    fixed = list(itertools.takewhile(lambda part: not any(c in part for c in "*?["), parts))
    return str(Path(*fixed)) if fixed else "."


def collect_inputs(args, camera: Optional[str] = None, notice: Optional[Callable[[str], None]] = None,
                   out_dir=None, options=None) -> list[BatchItem]:
    """Batch items from command-line inputs: video files, image folders, globs (of videos:
    one item each; of images: one image sequence) and manifest CSVs.

    An item's name (its folder under the batch's output directory) is its file's stem (an image
    folder's name; ``images``/``rgb``/``frames``: their parent's); the same name again gets -2,
    -3 in the order of the inputs' resolved paths. With ``out_dir``, a folder there whose
    summary.json is a run of one of the inputs keeps that input (adding an input of the same name
    to a batch does not move the others: a re-run skips what it completed), and a folder holding
    another input's run is not given to a new one; one input in several manifest rows keeps, per
    row, the folder whose run has the row's settings (a row without a value: the batch's
    ``options``), and a folder that is not a run's (a link, a damaged summary.json, a user's
    files) is left alone.

    The camera of an item is its manifest's ``camera``, else ``camera``, else a
    ``camera.json`` beside the input (the layout of ``flowmotion synth`` and of
    ../shared/data), else None (an assumed field of view); its ground truth the manifest's
    ``gt``, else a ``groundtruth.tum`` beside it.
    """
    entries: list[dict] = []
    for arg in args:
        arg = str(arg)
        p = Path(arg)
        if p.suffix.lower() == ".csv" and p.is_file():
            entries += read_manifest(p)
        elif any(c in arg for c in "*?["):
            matches = sorted(glob.glob(arg))
            if not matches:
                raise SourceError(f"no files match {arg}")
            if all(_is_image(m) for m in matches):
                entries.append({"input": arg, "folder": _glob_folder(arg)})  # one image sequence
            else:
                videos = [m for m in matches if _is_video(m)]
                if not videos:
                    raise SourceError(f"{arg} matches {len(matches)} files, none a video or an image")
                entries += [{"input": m} for m in videos]
        elif p.is_dir():
            files = sorted(str(f) for f in p.iterdir())
            if any(_is_image(f) for f in files):
                entries.append({"input": arg})
            else:
                videos = [f for f in files if _is_video(f)]
                if not videos:
                    raise SourceError(f"{arg}: no images or videos in this folder")
                entries += [{"input": v} for v in videos]
        else:
            entries.append({"input": arg})
    unique, seen = [], {}  # (entry, its identity, its folder's base name), in the arguments' order
    for e in entries:
        key = (e["input"] if "folder" in e else os.path.realpath(e["input"]),
               *(e.get(c) for c in INPUT_COLUMNS[1:]), tuple(sorted(e.get("settings", {}).items())))
        if key in seen:
            if notice:
                notice(f"{e['input']} is given more than once (as {seen[key]}): measured once")
            continue
        seen[key] = e["input"]
        src = Path(e["folder"]) if "folder" in e else Path(e["input"].rstrip("/*"))
        base = (src.stem if src.suffix and "folder" not in e else src.name) or "input"
        if base in ("images", "rgb", "frames") and src.parent.name:  # a dataset's image folder
            base = src.parent.name
        base = re.sub(r"[^\w.+-]", "_", base) or "input"  # a directory name, never a pattern
        unique.append((e, key, base))
    unique = _rows_once(unique, options, notice)
    names = _folder_names(unique, out_dir, notice, options)
    items = []
    for k, (e, key, base) in enumerate(unique):
        name = names[k]
        src = Path(e["folder"]) if "folder" in e else Path(e["input"].rstrip("/*"))
        folders = [src if src.is_dir() else src.parent, src.parent]
        cam = e.get("camera") or camera or _beside(folders, "camera.json")
        gt = e.get("gt") or _beside(folders, "groundtruth.tum")
        items.append(BatchItem(name, e["input"], cam, gt, e.get("timestamps"), dict(e.get("settings", {})),
                               gt_found=bool(gt) and not e.get("gt"), origin=e.get("origin", "")))
    return items


def _row_settings(unique: list, ks: list, options) -> dict:
    """Per row ``k`` of one input (``ks``): its values of the settings any of those rows sets,
    a row without one having the batch's ``options``' (without ``options``: its own only)."""
    differ = sorted({key for k in ks for key in unique[k][0].get("settings", {})})
    return {k: {key: unique[k][0].get("settings", {}).get(key, getattr(options, key, None)) for key in differ
                if key in unique[k][0].get("settings", {}) or options is not None} for k in ks}


def _rows_once(unique: list, options, notice) -> list:
    """``unique`` without the rows of an input that, with the batch's ``options`` for the values
    they leave out, are an earlier row of it again (a row of 300 samples and an empty one under
    ``--samples 300``: measured once, as a row given twice is)."""
    if options is None:
        return unique
    by_input: dict = {}
    for k, (e, key, base) in enumerate(unique):
        by_input.setdefault(key[:len(INPUT_COLUMNS)], []).append(k)
    dropped = set()
    for ks in by_input.values():
        if len(ks) < 2:
            continue
        own, first = _row_settings(unique, ks, options), {}
        for k in ks:
            same = json.dumps(own[k], sort_keys=True, default=str)
            if same in first:
                dropped.add(k)
                if notice:
                    notice(f"{unique[k][0]['input']} is given more than once (as {unique[first[same]][0]['input']}: "
                           f"the same settings, the batch's where a row leaves them out): measured once")
            else:
                first[same] = k
    return [u for k, u in enumerate(unique) if k not in dropped]


def _folder_names(unique: list, out_dir, notice, options=None) -> dict:
    """The folder name of every input (``unique``: (entry, identity, base name)), by index: its
    base name, the same name again numbered; with ``out_dir``, the folders its runs hold kept."""
    # The same name again gets -2, -3 in the order of the inputs' resolved paths (then their
    # manifest values), not of the arguments: the same inputs in another order keep their folders.
    def order(k: int) -> tuple:
        e, key, base = unique[k]
        return base, os.path.realpath(e["input"]), repr(key[1:])

    names: dict = {}
    held, kept_out = _folders_held(out_dir) if out_dir is not None else ({}, {})
    by_input: dict = {}
    for k, (e, key, base) in enumerate(unique):
        by_input.setdefault(os.path.realpath(e["input"]), []).append(k)
    for resolved, ks in by_input.items():  # a folder that holds an input's run keeps it
        pattern = re.escape(unique[ks[0]][2]) + r"(-\d+)?"
        folders = sorted((f for f in held.get(resolved, ()) if re.fullmatch(pattern, f[0])),
                         key=lambda f: (len(f[0]), f[0]))
        if len(ks) == 1 and folders:
            names[ks[0]] = folders[0][0]
            continue
        own = _row_settings(unique, ks, options)
        for name, settings in folders:  # one input in several rows: a folder goes to the one row it matches
            matching = [k for k in ks if _same_settings(own[k], settings)]
            if len(matching) == 1 and matching[0] not in names:
                names[matching[0]] = name
        mine = {names[k] for k in ks if k in names}
        left = [name for name, _ in folders if name not in mine]
        if left and any(k not in names for k in ks) and notice:  # said, not done silently (fifth review)
            notice(f"{', '.join(str(Path(out_dir) / n) for n in left)} hold{'s' if len(left) == 1 else ''} runs of "
                   f"{unique[ks[0]][0]['input']} with settings no row of this batch has: left as they are (the rows "
                   f"without a folder of their settings get new ones)")
    taken = set(names.values()) | {name for folders in held.values() for name, _ in folders} | set(kept_out)
    for k in sorted(range(len(unique)), key=order):  # said where a name is not given: whose folder it is
        name = unique[k][2]
        if k not in names and name in kept_out and notice:
            notice(f"{Path(out_dir) / name} {kept_out[name]}: left alone (the input {unique[k][0]['input']} gets "
                   f"another folder)")
    for k in sorted(range(len(unique)), key=order):
        if k in names:
            continue
        base = unique[k][2]
        name, n = base, 2
        while name in taken:
            name, n = f"{base}-{n}", n + 1
        taken.add(name)
        names[k] = name
    return names


def _folders_held(out_dir) -> tuple:
    """What the folders under ``out_dir`` hold: ``{resolved input: [(folder name, its run's
    settings)]}`` from each one's summary.json (or, where a killed ``--overwrite`` run left none,
    its ``.flowmotion-previous/``'s), and ``{folder name: why it is not a run's}`` of the folders
    a batch must not write into: a link, a summary.json that is a link, cannot be read or is not
    a run's, or files without one (a user's folder)."""
    from .pipeline import LOCK_INFO, PREVIOUS_DIR, stashed_outputs

    held: dict = {}
    kept_out: dict = {}
    try:
        entries = sorted(Path(out_dir).iterdir())
    except OSError:
        return held, kept_out
    for folder in entries:
        try:
            if folder.is_symlink():
                if folder.is_dir():
                    kept_out[folder.name] = "is a link to another folder"
                continue
            if not folder.is_dir():
                continue
            stash = folder / PREVIOUS_DIR
            if (stash.exists() or stash.is_symlink()) and stashed_outputs(folder) is None:
                kept_out[folder.name] = f"holds a {PREVIOUS_DIR} that is not flowmotion's"
                continue
            path = next((p for p in (folder / "summary.json", stash / "summary.json")
                         if p.exists() or p.is_symlink()), None)
            if path is None:
                if any(p.name not in (LOCK_INFO, PREVIOUS_DIR) for p in folder.iterdir()):
                    kept_out[folder.name] = "holds files but no summary.json of a run"
                continue
            if path.is_symlink():
                kept_out[folder.name] = "has a summary.json that is a link"
                continue
            summary = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            kept_out[folder.name] = "has a summary.json that cannot be read"
            continue
        given = summary.get("input") if isinstance(summary, dict) else None
        resolved = given.get("resolved") or (os.path.realpath(given["path"]) if isinstance(given.get("path"), str)
                                             else "") if isinstance(given, dict) else ""
        if not isinstance(resolved, str) or not resolved:
            kept_out[folder.name] = "has a summary.json that is not a run's"
            continue
        settings = summary.get("settings")
        held.setdefault(resolved, []).append((folder.name, settings if isinstance(settings, dict) else {}))
    return held, kept_out


def _same_settings(given: dict, recorded: dict) -> bool:
    """Whether a manifest row's own settings (``given``) are what a run recorded (its
    summary.json's ``settings``), compared as JSON."""
    def as_json(value):
        return json.loads(json.dumps(value, default=str))

    return all(key in recorded and as_json(value) == as_json(recorded[key]) for key, value in given.items())


# Settings that only mean something with another: what a manifest row gives without it is refused
NEEDS = {"smooth_lag": "smooth", "smooth_model": "smooth", "smooth_omega_noise": "smooth",
         "smooth_heading_noise": "smooth", "gt_match": "gt", "gt_offset": "gt", "gt_format": "gt"}


def check_items(items: list, options) -> None:
    """Refuse, before any work, an input whose settings (its manifest row's over the batch's
    ``options``) a run would refuse, or that set what they would not use: a row that gives
    ``smooth_lag`` without smoothing, ``gt_match`` without a ground truth, ``end`` before the
    batch's ``start``. The message names the manifest row and its columns.

    Raises :class:`flowmotion.errors.SourceError` (a manifest that cannot be run: exit 3).
    """
    from .config import setting
    from .pipeline import validate_options

    def column(name: str) -> str:
        try:
            return setting(name).column
        except KeyError:
            return name

    for item in items:
        if not item.settings:
            continue
        where = item.origin or item.input
        opts = replace(options, **item.settings)
        for name in item.settings:
            need = NEEDS.get(name)
            if need == "smooth" and not opts.smooth:
                raise SourceError(f"{where}: {column(name)} needs smooth (true in the row, or --smooth)")
            if need == "gt" and not (item.gt or opts.gt):
                raise SourceError(f"{where}: {column(name)} needs a ground truth (a gt column, or a "
                                  f"groundtruth.tum beside the input)")
        try:
            validate_options(opts, column)
        except OptionsError as exc:
            raise SourceError(f"{where}: {exc}") from None


# The notice of an input run without the groundtruth.tum found beside it (_plan_item, _other_run)
_GT_LEFT_OUT = "(found beside the input) is not used"


def _plan_item(item: BatchItem, cam, opts, say: Callable[[str], None]) -> tuple:
    """``plan_run`` of an input, and the options it ran with: a groundtruth.tum found beside
    the input (nobody named it) that cannot be matched to its frames (another clock: TUM's
    Unix times against an image folder's 0 s) does not fail the input, which runs without it
    and says why."""
    from .pipeline import plan_run

    try:
        return plan_run(item.input, cam, opts, say), opts
    except GroundTruthError as exc:
        if not item.gt_found or opts.gt is None:
            raise
        say(f"{item.gt} {_GT_LEFT_OUT}: {exc}; name it in a manifest's gt column to match "
            f"it otherwise (--gt-offset, --gt-match)")
        opts = replace(opts, gt=None)
        return plan_run(item.input, cam, opts, say), opts


def _beside(folders, filename: str) -> Optional[str]:
    for folder in folders:
        if (folder / filename).is_file():
            return str(folder / filename)
    return None


# Settings that do not change what a run writes (a re-run with other values may skip it).
_RESULT_NEUTRAL_SETTINGS = ("jobs", "overwrite", "masks", "timestamps", "extra_sinks", "origin", "policy")
# Settings that change no row of a run that does not smooth
_SMOOTHING_SETTINGS = ("smooth_lag", "smooth_model", "smooth_omega_noise", "smooth_heading_noise")


def _other_run(previous: dict, item: "BatchItem", opts) -> str:
    """What differs between a completed run's summary.json and this input with these
    settings ("" when nothing does: the run may be skipped). Compared as the run records them
    (:func:`flowmotion.pipeline.summary_settings`: a policy's values of its settings), the
    status policy too (a summary written before it had none: the default's), and the smoothing
    settings only where a run smooths."""
    from dataclasses import asdict

    from .core.status_policy import DEFAULT_POLICY
    from .measure import registered_names
    from .pipeline import run_policy, summary_settings

    given = previous.get("input") if isinstance(previous.get("input"), dict) else {}
    resolved = given.get("resolved") or (os.path.realpath(given["path"]) if isinstance(given.get("path"), str) else "")
    if resolved != os.path.realpath(item.input):
        return f"another input ({resolved or given.get('path', '?')}; this one is {os.path.realpath(item.input)})"
    policy = run_policy(opts)
    neutral = set(_RESULT_NEUTRAL_SETTINGS) | (set() if opts.smooth else set(_SMOOTHING_SETTINGS))
    now = json.loads(json.dumps({k: v for k, v in summary_settings(opts, policy).items() if k not in neutral},
                                default=str))
    before = dict(previous.get("settings", {}))
    now.update({f"status_policy.{k}": v for k, v in asdict(policy).items()})
    before.update({f"status_policy.{k}": v for k, v in (previous.get("status_policy")
                                                         or asdict(DEFAULT_POLICY)).items()})
    _resolve_paths(now, before, previous)
    if item.gt_found and before.get("gt") is None and any(
            _GT_LEFT_OUT in str(n) for n in previous.get("notices", [])):
        now["gt"] = None  # found beside the input and left out (another clock) then, as it would be now
    now["registered"], before["registered"] = registered_names(opts.flow, opts.estimator), previous.get("registered", {})
    changed = sorted(k for k, v in now.items() if k in before and before[k] != v)
    if changed:
        return "the same input with other settings (" + ", ".join(
            f"{_setting_name(k)} {before[k]!r} -> {now[k]!r}" for k in changed[:3]) \
            + (", ..." if len(changed) > 3 else "") + ")"
    return ""


def _resolve_paths(now: dict, before: dict, previous: dict) -> None:
    """The settings that name a file (``gt``) as the file they name, in both: a relative path
    means another file from another current folder, and the same file given another way (a
    manifest read from elsewhere, ``./``, a link) is the same setting. The completed run's is
    its summary.json's ``ground_truth.resolved`` (a summary written before that field: its
    path as given, resolved from the current folder)."""
    if now.get("gt") is not None:
        now["gt"] = os.path.realpath(str(now["gt"]))
    if before.get("gt") is not None:
        recorded = previous.get("ground_truth")
        resolved = recorded.get("resolved") if isinstance(recorded, dict) else None
        before["gt"] = resolved or os.path.realpath(str(before["gt"]))


def _setting_name(key: str) -> str:
    """A setting as a message names it: its flag (``--samples``, not ``max_samples``); a status
    policy's field as ``status_policy.NAME``; what is not a flag (``gt``) as it is."""
    return flag_of(key) if key in {s.name for s in SETTINGS} else key


def _rate(pairs: int, seconds: float) -> float:
    """Pairs per second of worker time (NaN, null in batch_summary.json, without a pair or any time:
    nothing measured, not a rate of 0)."""
    return round(pairs / seconds, 2) if seconds > 0 and pairs > 0 else float("nan")


def _again(overwrite: bool, what: str) -> str:
    """How to go on after a stopped batch: run it again (what that measures differs with
    ``--overwrite``)."""
    if overwrite:
        return (f"run the same batch again to measure {what} (with --overwrite every input is measured again; without "
                f"it, an input whose folder holds a completed run is skipped, also one completed before this batch)")
    return f"run the same batch again to measure {what} (completed inputs are skipped)"


def _written(run_dir: Path, worker_s: float, exc: BaseException) -> dict:
    """What an input that ``exc`` stopped early has written (from its summary.json): pairs,
    statuses counted, and pairs per second of its chunks' worker time; nothing where it
    stopped before its first pair and the previous outputs there were put back (their
    summary.json counts an earlier run's pairs)."""
    from .pipeline import run_ending

    if run_ending(exc).previous_restored:
        return {"pairs": 0, "counts": {}, "pairs_per_s": float("nan")}
    done = _summary_of(run_dir)
    pairs = done.get("frames_processed", 0)
    return {"pairs": pairs, "counts": done.get("counts", {}), "pairs_per_s": _rate(pairs, worker_s)}


def _signal_name(exc: BaseException) -> str:
    return "SIGTERM" if isinstance(exc, Terminated) else "SIGINT"


def _stopped_message(exc: BaseException, run_dir: Path, pairs: int, n_pairs: int, overwrite: bool = False) -> str:
    """The row message of the input a signal stopped while it was written: what its folder
    holds now (this batch's pairs, or the earlier run's outputs put back) and how to go on."""
    from .pipeline import run_ending

    how = f"{exc.status} ({_signal_name(exc)})" if isinstance(exc, Interrupted) else "interrupted (SIGINT)"
    again = _again(overwrite, "this input again from its start")
    if run_ending(exc).previous_restored:
        before = _summary_of(run_dir)
        held = (f" ({before.get('status', '?')!r}, {before.get('frames_processed', 0)} frame pairs)"
                if before else "")
        return (f"{how} before its first frame pair: {run_dir} holds the earlier run's outputs{held}, put back as "
                f"they were; {again}")
    said = (exc.status if isinstance(exc, Interrupted) else "interrupted")
    if not pairs:
        return (f"{how} before its first frame pair: {run_dir} holds no pairs (its summary.json says {said!r}); "
                f"{again}")
    return (f"{how} after {pairs} of its {n_pairs} frame pairs: {run_dir} holds them (its summary.json says "
            f"{said!r}); {again}")


def _summary_of(run_dir: Path) -> dict:
    """A run directory's summary.json, or {} (absent or unreadable)."""
    try:
        return json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return {}


WORKER_CONFIG = {
    # Dask's nanny starts workers with MALLOC_TRIM_THRESHOLD_=65536 (to hand unmanaged memory back
    # to the system). Any explicit threshold also turns off glibc's sliding mmap threshold, so every
    # frame-sized array (a 640x480 float32 is 1.2 MB) is a fresh mmap, zeroed page by page:
    # measured on TartanAir, 3.8x the page faults and about 12 ms more system time per pair
    # (0.4 -> 1.1 s per 60 pairs) for 10 MiB less resident memory. Unset for flowmotion's workers.
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
}


def local_cluster(n_workers: Optional[int] = None, **kwargs):
    """A ``distributed.LocalCluster`` as ``flowmotion batch`` starts it: ``n_workers`` worker
    processes (default: every core) of one thread each, started with :data:`WORKER_CONFIG`
    (a ``MALLOC_TRIM_THRESHOLD_`` set in this process's environment is kept: it is the user's).

    Other keyword arguments go to ``LocalCluster`` (e.g. ``dashboard_address=None``).

    Examples
    --------
    Two workers, and the run directories of two videos under ``out/``::

        from distributed import Client
        with local_cluster(2) as cluster, Client(cluster) as client:
            result = run_batch(collect_inputs(["a.mp4", "b.mp4"]), "out", client)
    """
    import dask
    from distributed import LocalCluster

    from .parallel import default_jobs

    config = {k: v for k, v in WORKER_CONFIG.items() if k.rsplit(".", 1)[-1] not in os.environ}
    kwargs.setdefault("threads_per_worker", 1)
    kwargs.setdefault("processes", True)
    with dask.config.set(config):
        return LocalCluster(n_workers=n_workers or default_jobs(), **kwargs)


def decode_threads(worker_threads_by_host: Optional[dict]) -> int:
    """FFmpeg's decoding threads for a task on this Dask worker: this host's cores shared by
    the worker threads on it, at least one.

    Worker threads as many as the cores (the default) decode on one thread each: FFmpeg's own
    threads would only compete with the other workers, at about a third more CPU per decoded
    frame. Fewer workers than cores (``--workers 1`` on 2 cores) leave cores free, and
    FFmpeg's threads decode the next frames on them while the task measures the last ones,
    as in ``flowmotion run``. One outside a worker, or for a host the batch did not see at
    its start.
    """
    from .parallel import default_jobs

    try:
        from distributed import get_worker
        from distributed.comm import get_address_host

        threads = (worker_threads_by_host or {}).get(get_address_host(get_worker().address))
    except (ImportError, ValueError):  # not on a worker
        threads = None
    return max(1, default_jobs() // threads) if threads else 1


def _worker_threads_by_host(client) -> dict:
    out: dict = {}
    from distributed.comm import get_address_host

    for address, threads in _nthreads(client).items():
        try:
            host = get_address_host(address)
        except ValueError:
            continue
        out[host] = out.get(host, 0) + int(threads)
    return out


def measure_chunk(input_path: str, settings: MeasureSettings, source: SourceSpec, first_pair: int,
                  end_pair: int) -> ChunkResult:
    """Measure pairs ``[first_pair, end_pair)`` of an input (a worker's task), read as the
    whole run reads it (``source``: :meth:`flowmotion.io.video.SourceSpec.open_pairs`).

    FFmpeg decodes on ``source.decode_threads`` threads; without them, on ``cores // worker
    threads`` of this host (``source.worker_threads_by_host``), at least one
    (:func:`decode_threads`). OpenCV and BLAS run on one thread.
    """
    from .parallel import single_threaded_numerics

    with single_threaded_numerics():
        t0 = time.perf_counter()
        _, frames = source.open_pairs(input_path, first_pair, end_pair,
                                      decode_threads=source.decode_threads
                                      or decode_threads(source.worker_threads_by_host))
        out = ChunkResult(None)
        frames = iter(frames)
        try:
            for prev, frame, decode in frame_pairs(frames):
                if prev is None:
                    if first_pair == 0:
                        out.first = frame
                    continue
                m = measure_pair(prev, frame, settings)
                m.timings["decode"] = decode  # reading the pair's second frame, on the worker
                out.measurements.append(m)
                if len(out.measurements) == end_pair - first_pair:
                    break
        except TruncatedInputError as exc:
            out.truncated = str(exc)
        frames.close()  # the reader of the frame beyond the chunk
        # Fewer pairs than planned without a TruncatedInputError: the input ends here (a count
        # the container estimates, e.g. Matroska with a variable frame rate), as in a whole run;
        # the later chunks of the input read nothing.
        out.seconds = time.perf_counter() - t0
        return out


def _chunks(n_pairs: int, chunk_pairs: int) -> list[tuple[int, int]]:
    """``[first, end)`` pair ranges of at most ``chunk_pairs``, as equal as they can be (119
    pairs in chunks of 100: 60 + 59, not 100 + 19: the last task of a batch is not a long one)."""
    if n_pairs <= 0:
        return []
    count = -(-n_pairs // max(int(chunk_pairs), 1))
    bounds = [round(k * n_pairs / count) for k in range(count + 1)]
    return list(zip(bounds[:-1], bounds[1:]))


def guided_chunks(n_pairs: list, threads: int) -> list:
    """Pair ranges per input when ``chunk_pairs`` is not given: guided self-scheduling.

    Walking the batch in order with ``R`` pairs not yet given to a task, the next task takes
    ``ceil(R / threads)`` pairs, between ``MIN_CHUNK_PAIRS`` and
    ``DEFAULT_CHUNK_PAIRS`` (and no more than the input has left; a remainder smaller than
    ``MIN_CHUNK_PAIRS`` joins the task before it, or the task leaves ``MIN_CHUNK_PAIRS``).
    Tasks are long while there is much work left (a task costs a video open and a seek, about
    0.1 s) and short at the end, so the batch does not end with one worker finishing a long
    task while the others idle.

    Parameters
    ----------
    n_pairs : list of int
        Pairs of each input, in the batch's order.
    threads : int
        Worker threads of the cluster.

    Returns
    -------
    list of list of (first, end)
        Per input, its ``[first, end)`` pair ranges in order (empty for an input without pairs).

    References
    ----------
    C. D. Polychronopoulos and D. J. Kuck, "Guided self-scheduling: a practical scheduling
    scheme for parallel supercomputers", IEEE Trans. Computers C-36(12), 1987.
    """
    remaining = sum(max(int(n), 0) for n in n_pairs)
    divisor = max(int(threads), 1)
    plans = []
    for n in n_pairs:
        ranges, first, n = [], 0, max(int(n), 0)
        while first < n:
            size = min(DEFAULT_CHUNK_PAIRS, max(MIN_CHUNK_PAIRS, -(-remaining // divisor)), n - first)
            if 0 < n - first - size < MIN_CHUNK_PAIRS:  # no task smaller than the least
                size = n - first if n - first <= DEFAULT_CHUNK_PAIRS else n - first - MIN_CHUNK_PAIRS
            ranges.append((first, first + size))
            first += size
            remaining -= size
        plans.append(ranges)
    return plans


@dataclass
class BatchResult:
    """Per input: its run directory and its row of batch_summary.csv."""

    out_dir: Path
    rows: list
    files: dict
    chunk_pairs: int = 0  # pairs per task: the largest task's
    chunk_sizes: list = field(default_factory=list)  # pairs of every task, in the order submitted


SUMMARY_COLUMNS = ("name", "input", "status", "pairs", "pairs_per_s", "omega_error_median_deg_per_frame", "counts", "message",
                   "run_dir")


def _omega_error(summary: dict) -> float:
    """Median omega error (deg/frame) of a run against its ground truth: its summary's
    ``accuracy`` (``run --gt``'s own, matched by its rule); NaN without one."""
    accuracy = summary.get("accuracy") if isinstance(summary, dict) else None
    value = accuracy.get("omega_error_median_deg_per_frame") if isinstance(accuracy, dict) else None
    return float(value) if isinstance(value, (int, float)) else float("nan")


class _Window:
    """Chunk futures submitted ahead across all inputs, handed back input by input, chunk by
    chunk.

    Two bounds: at most one unfinished task per worker thread (a task is submitted when a
    thread is free, so Dask places it on that free worker: tasks submitted ahead of time sit
    in the queue of whichever worker Dask picked then, and one worker then works through two
    chunks while the other idles; Dask's own queuing applies to large groups of tasks only),
    and at most ``window_pairs`` pairs held in submitted chunks, running or finished and
    waiting for the client's turn (a bound on memory, about 0.12 MB per pair, and on how far
    the workers run ahead of the writing; counted in pairs, not chunks, so that short chunks
    finished behind a long one do not leave a worker idle). Both are read again as workers
    come and go (``window_pairs=None``: ``WINDOW_PAIRS_PER_THREAD`` per worker thread)."""

    def __init__(self, client, tasks: list, window_pairs: Optional[int] = None):
        import threading

        self.client = client
        self.tasks = deque(tasks)  # (item index, chunk index, args), not submitted yet
        self.window_pairs = window_pairs
        self.inflight: deque = deque()  # (item, chunk, future, pairs)
        self.head = None  # the entry being waited for or read (popped from inflight)
        self.exhausted = False
        self.submitted = 0
        self.finished = threading.Event()  # set by every future that finishes (from Dask's thread)

    def _held(self) -> list:
        """(item, chunk, future, pairs) of every chunk submitted and not yet read."""
        return list(self.inflight) + ([self.head] if self.head is not None else [])

    def _threads(self) -> int:
        try:
            return max(1, sum(self.client.nthreads().values()))
        except Exception:  # noqa: BLE001 - the scheduler is away: _wait says so
            return 1

    def _fill(self) -> None:
        if self.exhausted:
            return
        threads = self._threads()
        limit = self.window_pairs or WINDOW_PAIRS_PER_THREAD * threads
        held = self._held()
        busy = sum(1 for entry in held if not entry[2].done())
        pairs = sum(entry[3] for entry in held)
        # An input with a failed chunk gets no more (it is dropped when the client reaches it).
        failed = {entry[0] for entry in held if entry[2].status in ("error", "cancelled")}
        while busy < threads:
            if not self.tasks:
                self.exhausted = True
                return
            k = next((k for k, task in enumerate(self.tasks) if task[0] not in failed), None)
            if k is None:
                return
            item, chunk, args = self.tasks[k]
            size = args[4] - args[3]
            if held and pairs + size > limit:
                return
            del self.tasks[k]
            key = f"flowmotion-chunk-{args[-1]}-{chunk}-{time.time_ns()}"
            self.submitted += 1
            # First in, first out (the client consumes in order): earlier chunks have higher priority.
            # A chunk that raises is run once more (a shared file system's hiccup); a worker that dies
            # is Dask's to recover from (its tasks run again elsewhere), not a retry.
            future = self.client.submit(measure_chunk, *args[:-1], key=key, retries=CHUNK_RETRIES, pure=False,
                                        priority=-self.submitted)
            future.add_done_callback(lambda _: self.finished.set())
            self.inflight.append((item, chunk, future, size))
            held.append(self.inflight[-1])
            busy += 1
            pairs += size

    def results(self, item: int) -> Iterator[ChunkResult]:
        """The chunk results of ``item`` in order (its futures are released as they are read)."""
        while True:
            self._fill()
            if not self.inflight or self.inflight[0][0] != item:
                return
            self.head = self.inflight.popleft()
            future = self.head[2]
            try:
                result = self._wait(future)
                yield result
            finally:
                self.head = None
                future.release()

    def _wait(self, future):
        """The future's result. Waits in steps of at most ``WAIT_STEP_S``, and submits the next
        task whenever any task finishes; a stop request (Ctrl-C, SIGTERM) is honoured within
        one step, and a cluster left without workers for ``NO_WORKERS_TIMEOUT_S``, or a lost
        scheduler, is an :class:`EngineError` instead of a wait without end."""
        alone_since = None
        while True:
            self.finished.clear()  # before the checks: a future finishing after them sets it again
            if future.done():  # first: a failed chunk must not let its input's next chunk be submitted
                return self._result(future)
            self._fill()
            self.finished.wait(WAIT_STEP_S)
            raise_if_stopped()
            if future.done():
                continue
            if self.client.status not in ("running", "connecting", "newly-created"):
                raise EngineError(f"the Dask client is {self.client.status}; the finished inputs are written")
            if _nthreads(self.client):
                alone_since = None
            elif alone_since is None:
                alone_since = time.monotonic()
            elif time.monotonic() - alone_since > NO_WORKERS_TIMEOUT_S:
                raise EngineError(f"the Dask cluster has had no workers for {NO_WORKERS_TIMEOUT_S:.0f} s; "
                                  "the finished inputs are written")

    def _result(self, future):
        """A finished future's result; a chunk the cluster cancelled (the scheduler lost, say)
        is the engine's failure, not its input's."""
        if future.status == "cancelled":
            reason = ""
            try:
                future.result()
            except Exception as exc:  # noqa: BLE001 - only its reason is wanted
                reason = str(getattr(exc, "reason", "") or "")
            raise EngineError("the Dask cluster cancelled a chunk" + (f" ({reason})" if reason else "") +
                              "; the finished inputs are written")
        return future.result()

    def drop(self, item: int) -> None:
        """Cancel what is left of ``item`` (it failed or was interrupted), also its chunks not
        submitted yet."""
        for entry in self.inflight:
            if entry[0] == item:
                entry[2].cancel()
        self.inflight = deque(entry for entry in self.inflight if entry[0] != item)
        self.tasks = deque(task for task in self.tasks if task[0] != item)

    def cancel_all(self) -> None:
        for _, _, future, _ in self.inflight:
            future.cancel()
        self.inflight.clear()
        self.exhausted = True


def _nthreads(client) -> dict:
    """``client.nthreads()``; a scheduler that cannot be reached is an :class:`EngineError`."""
    try:
        return client.nthreads()
    except Exception as exc:  # noqa: BLE001 - CommClosedError, OSError, TimeoutError, ...
        raise EngineError(f"lost the Dask scheduler ({type(exc).__name__}); the finished inputs are "
                          "written") from None


def _wait_for_workers(client, notice: Optional[Callable[[str], None]]) -> None:
    """Return once the cluster has a worker: the chunk plan is made for the threads there are.
    A cluster without any for ``NO_WORKERS_TIMEOUT_S`` is an :class:`EngineError`."""
    if _nthreads(client):
        return
    if notice:
        notice(f"waiting up to {NO_WORKERS_TIMEOUT_S:.0f} s for a Dask worker to join the scheduler")
    t0 = time.monotonic()
    while not _nthreads(client):
        raise_if_stopped()
        if time.monotonic() - t0 > NO_WORKERS_TIMEOUT_S:
            raise EngineError(f"the Dask cluster has had no workers for {NO_WORKERS_TIMEOUT_S:.0f} s")
        time.sleep(WAIT_STEP_S)


@dataclass(frozen=True)
class BatchSettings:
    """How :func:`run_batch` carries a batch out (what is not a run's setting: those are the
    :class:`flowmotion.RunOptions` shared by its inputs). The rows do not depend on any of it
    but ``overwrite`` (which inputs run) and the field of view.

    Attributes
    ----------
    chunk_pairs : int, optional
        Pairs per task; an input with more pairs is split into equal chunks. Default
        (:func:`guided_chunks`): long tasks first and short ones at the end, 10 to 100 pairs
        each.
    overwrite : bool
        Run again inputs whose summary.json says ``completed`` (otherwise they are skipped;
        other existing run directories are replaced).
    hfov : float
        Horizontal field of view (degrees) assumed for items without a camera.
    auto_fallback_hfov : float, optional
        For items whose camera is ``"auto"``: the field of view assumed (with a warning) where
        the clip does not determine the focal length; None (default): such an item fails with
        the reason (:class:`~flowmotion.errors.NotObservableError`).
    window : int, optional
        Pairs held at once in submitted chunks, running or finished and waiting for their
        turn to be written (default: ``WINDOW_PAIRS_PER_THREAD`` = 300 per worker thread, read
        again as workers come and go; about 0.12 MB per pair). Tasks are submitted one per free
        worker thread, so at most one runs per thread; a chunk larger than the window is
        submitted when nothing else is held.
    decode_threads : int, optional
        FFmpeg's decoding threads per task. Default: the host's cores shared by its worker
        threads, at least one (:func:`decode_threads`).
    """

    chunk_pairs: Optional[int] = None
    overwrite: bool = False
    hfov: float = 60.0
    auto_fallback_hfov: Optional[float] = None
    window: Optional[int] = None
    decode_threads: Optional[int] = None

    def __post_init__(self):
        for name in ("chunk_pairs", "window", "decode_threads"):
            check_integer(getattr(self, name), name, 1, optional=True, error=OptionsError)
        check_bool(self.overwrite, "overwrite")
        check_real(self.hfov, "hfov (a field of view, degrees)", 0.0, 180.0, lower_open=True, upper_open=True,
                   error=OptionsError)
        check_real(self.auto_fallback_hfov, "auto_fallback_hfov (a field of view, degrees)", 0.0, 180.0,
                   lower_open=True, upper_open=True, optional=True, error=OptionsError)


DEFAULT_BATCH = BatchSettings()


@moved_keywords(into("BatchSettings", ("chunk_pairs", "overwrite", "hfov", "auto_fallback_hfov", "window",
                                        "decode_threads"), "settings"))
def run_batch(items: list[BatchItem], out_dir, client, options=None, settings: BatchSettings = DEFAULT_BATCH,
              progress: Optional[Callable[[dict], None]] = None, notice: Optional[Callable[[str], None]] = None
              ) -> BatchResult:
    """Run every item into ``out_dir/<name>`` on a Dask ``client``.

    Parameters
    ----------
    items : list of BatchItem
    out_dir : path
    client : distributed.Client
    options : RunOptions
        Settings shared by every item (each item's fps, speed, timestamps and ground truth
        override them).
    settings : BatchSettings
        How the batch is carried out: chunk size, overwriting, the field of view of inputs
        without a camera, the window of pairs in flight, FFmpeg's threads.
    progress : callable(dict), optional
        Called after every written pair and input with the batch's counters.
    notice : callable(str), optional
        Told what the batch notices (waiting for workers, a worker lost, ...).

    Returns
    -------
    BatchResult; ``batch_summary.json`` and ``.csv`` are written in ``out_dir`` (and
    rewritten after every input, so an interrupted batch keeps them).
    """
    from .pipeline import RunOptions, run_policy

    if not isinstance(settings, BatchSettings):
        raise TypeError(f"settings must be a flowmotion.batch.BatchSettings, got {type(settings).__name__}")
    if not isinstance(items, (list, tuple)) or not all(isinstance(i, BatchItem) for i in items):
        raise TypeError("items must be a list of flowmotion.batch.BatchItem (collect_inputs, read_manifest)")
    if not hasattr(client, "submit"):
        raise TypeError(f"client must be a dask.distributed Client, got {type(client).__name__}")
    options = options or RunOptions()
    run_policy(options)  # the batch's own options (a policy that disagrees with them) before any row's
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    batch = _Batch(items, out_dir, options, progress, notice, overwrite=settings.overwrite)
    check_items(items, options)  # a manifest's rows as a whole, before anything is planned
    # Plan every input on the client first: bad input is reported before any work.
    for i, item in enumerate(items):
        batch.plan(i, item, settings)
    try:  # the chunks are planned for the worker threads there are
        if batch.pending:
            _wait_for_workers(client, notice)
        threads = sum(_nthreads(client).values()) or 1
        by_host = _worker_threads_by_host(client)
        batch.check_imports(client)
    except EngineError as exc:
        batch.not_run(exc)
        batch.save()
        raise
    tasks = batch.tasks(threads, by_host, settings.chunk_pairs, settings.decode_threads)
    batch.save()
    batch.report()
    win = _Window(client, tasks, settings.window)
    try:
        for i, item in enumerate(items):
            raise_if_stopped()
            if batch.plans[i] is not None:
                batch.write(i, item, win, client)
    except KeyboardInterrupt as exc:
        win.cancel_all()
        how = f"{exc.status} ({_signal_name(exc)})" if isinstance(exc, Interrupted) else "interrupted (SIGINT)"
        for row in batch.rows:
            if row["status"] == "pending":
                row["message"] = f"not started: the batch was {how} first; {_again(settings.overwrite, 'it')}"
        batch.save()
        raise
    batch.save()
    return BatchResult(out_dir, batch.rows, {k: str(v) for k, v in batch.files.items()},
                       batch.state.get("chunk_pairs", 0), batch.sizes)


class _Batch:
    """A batch's inputs as it runs them: their rows of batch_summary.json, their plans, the
    chunks to measure and the counters (:func:`run_batch` drives it)."""

    def __init__(self, items: list, out_dir: Path, options, progress, notice, overwrite: bool = False):
        self.items, self.out_dir, self.options, self.progress, self.notice = items, out_dir, options, progress, notice
        self.overwrite = overwrite  # --overwrite: a stopped row's advice says what a re-run then measures
        self.state = {"inputs": len(items), "inputs_done": 0, "failed": 0, "skipped": 0, "pairs_done": 0,
                      "pairs_total": 0, "started": time.perf_counter()}
        self.rows: list = []
        self.plans: list = []  # per input: (plan, options, messages, pairs) or None (skipped, failed)
        self.pending: list = []  # (item index, chunk arguments, pairs) of every input to run
        self.sizes: list = []  # pairs of every chunk
        self.files = {"json": out_dir / "batch_summary.json", "csv": out_dir / "batch_summary.csv"}

    def say(self, msg: str) -> None:
        if self.notice:
            self.notice(msg)

    def report(self, **current) -> None:
        if self.progress:
            self.progress(dict(self.state, **current))

    def plan(self, i: int, item: BatchItem, settings: BatchSettings) -> None:
        """Plan input ``i``: its row, and its chunks pending (or the row says why not: skipped, failed)."""
        run_dir = self.out_dir / item.name
        row = {"name": item.name, "input": item.input, "status": "pending", "pairs": 0, "pairs_per_s": float("nan"),
               "omega_error_median_deg_per_frame": float("nan"), "counts": {}, "message": "", "run_dir": ""}  # named once it holds this input's outputs
        self.rows.append(row)
        try:
            if item.camera == AUTO_CAMERA:
                cam = AUTO_CAMERA  # estimated by plan_run from the clip (flowmotion.calibrate)
            else:
                cam = load_camera(item.camera) if item.camera else None
            opts = replace(self.options, **item.settings, gt=item.gt or self.options.gt,
                           timestamps=read_timestamps(item.timestamps) if item.timestamps else self.options.timestamps,
                           overwrite=True)
            from .pipeline import previous_outputs_note, refuse_if_written

            refuse_if_written(run_dir)  # a live run's folder: its stash is not left over (fifth review)
            note = previous_outputs_note(run_dir) if not settings.overwrite else None
            if note:  # as `run` refuses the folder (fourth review: the batch deleted them without a word)
                raise OutputExistsError(f"{run_dir} is not empty (use --overwrite); {note}")
            if not settings.overwrite and _skipped(row, item, opts, run_dir, settings.hfov):
                self.state["skipped"] += 1
                self.plans.append(None)
                return
            plan, opts, cam, messages = _planned(item, cam, opts, settings.hfov, settings.auto_fallback_hfov)
            if self.notice:
                for msg in messages:  # said as the run would (also in its summary.json)
                    self.notice(f"{item.name}: warning: {msg}")
        except Exception as exc:  # noqa: BLE001 - reported; the rest of the batch goes on
            row.update(status="failed", run_dir="",
                       message=str(exc) if isinstance(exc, FlowmotionError) else f"{type(exc).__name__}: {exc}")
            self.state["failed"] += 1
            self.plans.append(None)
            self.say(f"{item.name}: failed: {exc}")
            return
        from .pipeline import plan_run, run_source

        n_pairs = plan.n_pairs
        if n_pairs is None:  # the container does not say: count the frames
            n_pairs = max(sum(1 for _ in plan.frames) - 1, 0)
            plan = replace(plan_run(item.input, cam, opts, lambda m: None), calibration=plan.calibration)
        source = run_source(opts, cam.fps)
        self.pending.append((i, (item.input, plan.settings, source, item.name), n_pairs))
        self.state["pairs_total"] += n_pairs
        self.plans.append((plan, opts, messages, n_pairs))

    def check_imports(self, client) -> None:
        """Fail, in one line each, the inputs whose registered flow method or estimator the
        workers cannot import (Dask pickles a module's function by reference; without this the
        input's chunks failed with Dask's multi-line deserialization error)."""
        cannot: dict = {}
        for i, (path, settings, source, name), n in list(self.pending):
            for what, module, qualname in settings.imported_functions():
                if (module, qualname) not in cannot:
                    answers = client.run(_import_error, module, qualname)
                    cannot[(module, qualname)] = next((f"{w}: {e}" for w, e in answers.items() if e), "")
                why = cannot[(module, qualname)]
                if why:
                    self.pending = [p for p in self.pending if p[0] != i]
                    self.plans[i] = None
                    self.state["pairs_total"] -= n
                    self.state["failed"] += 1
                    message = (f"the Dask workers cannot import {module}.{qualname}, the {what} ({why}): install "
                               f"the module there, put it on their PYTHONPATH or client.upload_file it")
                    self.rows[i].update(status="failed", run_dir="", message=message)
                    self.say(f"{name}: failed: {message}")
                    break

    def tasks(self, threads: int, by_host: dict, chunk_pairs: Optional[int], decode_threads: Optional[int]) -> list:
        """The chunks to measure, ``(item index, chunk, (path, settings, source, first, end, name))``:
        ``chunk_pairs`` each, or guided (:func:`guided_chunks`) for ``threads`` worker threads."""
        decode = None if decode_threads is None else max(1, int(decode_threads))
        pending = [(i, (path, settings, replace(source, worker_threads_by_host=by_host, decode_threads=decode), name),
                    n) for i, (path, settings, source, name), n in self.pending]
        if chunk_pairs:
            ranges = [_chunks(n_pairs, int(chunk_pairs)) for _, _, n_pairs in pending]
        else:
            ranges = guided_chunks([n_pairs for _, _, n_pairs in pending], threads)
        tasks = []
        for (i, (path, settings, source, name), _), chunks in zip(pending, ranges):
            for c, (a, b) in enumerate(chunks):
                tasks.append((i, c, (path, settings, source, a, b, name)))
        self.sizes = [args[4] - args[3] for _, _, args in tasks]
        self.state["chunk_pairs"] = max(self.sizes, default=0)
        return tasks

    def save(self) -> None:
        """batch_summary.json and .csv as they stand (strict JSON: an input without a ground
        truth, or without an omega, has null, not NaN)."""
        finite = [{k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in r.items()}
                  for r in self.rows]
        write_json_atomic(self.files["json"], {"inputs": finite, "counters": {k: v for k, v in self.state.items()
                                                                              if k != "started"},
                                               "wall_s": round(time.perf_counter() - self.state["started"], 3)})
        text = io.StringIO()
        w = csv.writer(text)
        w.writerow(SUMMARY_COLUMNS)
        for r in self.rows:
            w.writerow([json.dumps(r[c]) if c == "counts" else r[c] for c in SUMMARY_COLUMNS])
        write_text_atomic(self.files["csv"], text.getvalue())

    def not_run(self, exc) -> None:
        """The engine stopped the batch: what it did not reach failed with the reason."""
        for row in self.rows:
            if row["status"] == "pending":
                row.update(status="failed", message=f"not run: {exc}")

    def write(self, i: int, item: BatchItem, win: "_Window", client) -> None:
        """Track and write input ``i`` from its chunks' measurements as they arrive (its row says
        how it went; an engine failure stops the batch, any other failure only this input)."""
        from .pipeline import RunHooks, write_run

        plan, opts, messages, n_pairs = self.plans[i]
        row = self.rows[i]
        run_dir = self.out_dir / item.name
        row.update(status="running", run_dir=str(run_dir))
        worker_s = [0.0]

        def stream(timing):
            for chunk in win.results(i):
                worker_s[0] += chunk.seconds
                if chunk.first is not None:
                    yield chunk.first
                yield from chunk.measurements
                if chunk.truncated:
                    raise TruncatedInputError(chunk.truncated)

        def pair_progress(done, total):
            if done:
                self.state["pairs_done"] += 1
            self.report(current=item.name)

        try:
            result = write_run(plan, item.input, run_dir, opts, stream, jobs=sum(_nthreads(client).values()),
                               notices=messages, hooks=RunHooks(progress=pair_progress,  # its notices said, as run's
                                                                notice=lambda m: self.say(f"{item.name}: warning: {m}")))
        except KeyboardInterrupt as exc:
            row["status"] = exc.status if isinstance(exc, Interrupted) else "interrupted"
            row.update(_written(run_dir, worker_s[0], exc))
            row["message"] = _stopped_message(exc, run_dir, row["pairs"], n_pairs, self.overwrite)
            raise
        except EngineError as exc:  # the cluster, not this input: the batch cannot go on
            row.update(status="failed", message=str(exc), **_written(run_dir, worker_s[0], exc))
            win.cancel_all()
            self.not_run(exc)
            self.save()
            raise
        except TruncatedInputError as exc:  # as `flowmotion run`: the pairs before the break written, its summary says so
            win.drop(i)
            self.say(f"{item.name}: truncated: {exc}")
            self.done(i, {"status": "truncated", **_summary_of(run_dir)}, worker_s[0], str(exc))
            return
        except Exception as exc:  # noqa: BLE001 - this input failed; the batch goes on
            win.drop(i)
            from .pipeline import run_ending

            # what the run wrote before it failed (a full disk after 89 pairs: 89, not 0)
            wrote = _written(run_dir, worker_s[0], exc) if run_ending(exc).pairs_written else \
                {"pairs": 0, "counts": {}, "pairs_per_s": float("nan")}
            row.update(status="failed", **wrote,
                       message=str(exc) if isinstance(exc, FlowmotionError) else f"{type(exc).__name__}: {exc}")
            self.state["failed"] += 1
            self.say(f"{item.name}: failed: {exc}")
            self.save()
            return
        self.done(i, result.summary, worker_s[0])

    def done(self, i: int, summary: dict, worker_s: float, message: str = "") -> None:
        """Input ``i`` ran to its end (``completed``, or ``truncated`` where its stream ended
        early): its row is its run's ``summary`` (status, pairs, statuses counted, accuracy)."""
        pairs = summary.get("frames_processed", 0)
        self.rows[i].update(status=summary.get("status", "error"), pairs=pairs, counts=summary.get("counts", {}),
                            message=message,
                            # per worker thread: the input's chunks' own times (chunks measured ahead
                            # of their turn would make the client's writing time meaningless)
                            pairs_per_s=_rate(pairs, worker_s), omega_error_median_deg_per_frame=_omega_error(summary))
        self.state["inputs_done"] += 1
        self.report(current=self.items[i].name)
        self.save()


def _import_error(module: str, qualname: str) -> str:
    """On a worker: "" when ``module.qualname`` imports, else why not (one line)."""
    import importlib

    try:
        target = importlib.import_module(module)
        for part in qualname.split("."):
            target = getattr(target, part)
    except Exception as exc:  # noqa: BLE001 - said, in one line
        return f"{type(exc).__name__}: {exc}"
    return ""


def _other_camera(before: dict, item: BatchItem, hfov: float) -> str:
    """What differs between a completed run's camera (summary.json's ``camera``) and the one this
    input would run with ("" when nothing does): its file, ``auto``, or the field of view assumed
    for an input without a camera (``--hfov``)."""
    source = str(before.get("source", ""))
    if item.camera == AUTO_CAMERA:
        same = "calibration" in before or source.startswith(FALLBACK_NOTE)
        return "" if same else f"the same input with another camera ({source!r} -> 'auto')"
    if item.camera:
        from .pipeline import camera_file_identity

        now = camera_file_identity(item.camera)
        path, _, name = source.partition("#")
        resolved = before.get("resolved") or (os.path.realpath(path) + (f"#{name}" if name else "") if path else "")
        same = not before.get("assumed") and resolved == now.get("resolved") \
            and before.get("sha256", now.get("sha256")) == now.get("sha256")
        if same:
            return ""
        if resolved == now.get("resolved"):
            return f"the same input with another camera ({resolved} was edited since that run)"
        return f"the same input with another camera ({resolved or source!r} -> {now.get('resolved')!r})"
    assumed = assumed_camera(2, 2, hfov).source  # the source names the field of view, not the size
    return "" if source == assumed else f"the same input with another camera ({source!r} -> {assumed!r})"


def _skipped(row: dict, item: BatchItem, opts, run_dir: Path, hfov: float) -> bool:
    """Whether input ``item`` already completed in ``run_dir`` (its row then says so); a
    completed run of another input there is refused."""
    summary_path = run_dir / "summary.json"
    if not summary_path.is_file():
        return False
    try:
        previous = json.loads(summary_path.read_text())
    except (OSError, ValueError):
        previous = {}
    if not isinstance(previous, dict) or previous.get("status") != "completed":
        return False
    other = _other_run(previous, item, opts) or _other_camera(previous.get("camera", {}), item, hfov)
    if other:
        raise OutputExistsError(f"{run_dir} holds a completed run of {other}: --overwrite to replace it, or another "
                                "--out")
    row.update(status="skipped", run_dir=str(run_dir), pairs=previous.get("frames_processed", 0), counts=previous.get("counts", {}),
               message="completed before (use --overwrite)", pairs_per_s=float("nan"),  # not measured by this batch
               omega_error_median_deg_per_frame=_omega_error(previous))
    return True


def _planned(item: BatchItem, cam, opts, hfov: float, auto_fallback_hfov) -> tuple:
    """The plan of an input to run, its options, camera and the warnings its run will say:
    with its camera ``cam`` (a Camera, ``auto``: estimated from the clip, or the fallback field
    of view where the clip does not determine it; None: the assumed ``hfov``)."""
    if cam is None:
        info = probe_source(item.input, opts.fps, opts.orientation)
        cam = assumed_camera(info.width, info.height, hfov)
    messages: list = []
    try:
        plan, opts = _plan_item(item, cam, opts, messages.append)
    except NotObservableError as exc:
        if auto_fallback_hfov is None:
            raise
        info = probe_source(item.input, opts.fps, opts.orientation)
        cam = fallback_camera(info.width, info.height, auto_fallback_hfov, exc.reason)
        plan, opts = _plan_item(item, cam, opts, messages.append)
    if plan.calibration is not None:  # estimated once (at the source's size, before --resize)
        cam = plan.calibration.camera
    return plan, opts, cam, messages

