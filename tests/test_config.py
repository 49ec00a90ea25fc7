"""One configuration, written once (flowmotion.config): the library's defaults, `run` and
`batch`'s options, a manifest's columns, a --config file and docs/cli.md's table all come from
the schema, and a default is written nowhere else."""

import dataclasses
import inspect
import re
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

import flowmotion as fm
from flowmotion.config import DEFAULTS, SETTINGS, manifest_columns, options_table, parse_text, setting, \
    settings_from_toml
from flowmotion.errors import OptionsError
from flowmotion_cli.main import app
from flowmotion_cli.options import COMMAND_LINE_SETTINGS, field_value

ROOT = Path(__file__).resolve().parents[1]


def _command(name: str):
    import click

    group = typer.main.get_command(app)
    return group.get_command(click.Context(group), name)


def _options(name: str) -> dict:
    return {p.name: p for p in _command(name).params}


def test_choices_are_the_registries():
    from flowmotion.flow import FLOW_METHODS
    from flowmotion.io.groundtruth import GT_FORMATS, GT_MATCHES
    from flowmotion.io.video import ORIENTATIONS
    from flowmotion.measure import ESTIMATORS, PREWARP_MODES
    from flowmotion.samples import FB_CHECKS
    from flowmotion.smooth import MODELS

    registries = {"flow": FLOW_METHODS, "estimator": ESTIMATORS, "fb_check": FB_CHECKS, "prewarp": PREWARP_MODES,
                  "orientation": ORIENTATIONS, "gt_match": GT_MATCHES, "gt_format": GT_FORMATS,
                  "smooth_model": MODELS}
    assert {s.name for s in SETTINGS if s.kind == "choice"} == set(registries)
    for name, registry in registries.items():
        assert set(setting(name).choices) == set(registry), name
        assert setting(name).default in registry


def test_the_library_takes_its_defaults_from_the_schema():
    """RunOptions, MeasureSettings, the core estimator and the modules' named defaults are the
    schema's values (read from it, or the core's own that it reads)."""
    from flowmotion.measure import MeasureSettings
    from flowmotion.samples import DEFAULT_FB_CHECK
    from flowmotion.smooth import DEFAULT_HEADING_NOISE, DEFAULT_LAG, DEFAULT_MODEL, DEFAULT_OMEGA_NOISE
    from flowmotion.core.status_policy import DEFAULT_POLICY

    run_fields = {f.name: f for f in dataclasses.fields(fm.RunOptions)}
    for s in SETTINGS:
        assert run_fields[s.name].default == s.default, s.name
    measure_fields = {f.name: f.default for f in dataclasses.fields(MeasureSettings)}
    for name in ("flow", "fb_check", "estimator", "max_samples", "threshold_px", "flow_precision_px",
                 "prewarp", "prewarp_min_px", "seed"):
        assert measure_fields[name] == DEFAULTS[name], name
    core = fm.EstimatorConfig()  # estimate_egomotion's settings
    assert inspect.signature(fm.estimate_egomotion).parameters["config"].default == core
    for name in ("threshold_px", "flow_precision_px", "seed"):
        assert getattr(core, name) == DEFAULTS[name], name
    # The status rules' settings are fields of the one policy the stages share.
    assert measure_fields["policy"] is core.policy is DEFAULT_POLICY
    assert (DEFAULT_FB_CHECK, DEFAULT_LAG, DEFAULT_MODEL, DEFAULT_OMEGA_NOISE, DEFAULT_HEADING_NOISE) == \
        (DEFAULTS["fb_check"], DEFAULTS["smooth_lag"], DEFAULTS["smooth_model"], DEFAULTS["smooth_omega_noise"],
         DEFAULTS["smooth_heading_noise"])
    for s in SETTINGS:
        if s.section == "status":
            assert getattr(DEFAULT_POLICY, s.name) == s.default, s.name


def _code_only(text: str) -> str:
    """The text with its comments and docstrings blanked (line numbers kept)."""
    import io
    import tokenize

    out = list(text)
    lines = text.splitlines(keepends=True)
    offsets = [0]
    for line in lines:
        offsets.append(offsets[-1] + len(line))
    previous = None
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        blank = tok.type == tokenize.COMMENT or (tok.type == tokenize.STRING and previous in (
            None, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT, tokenize.NL))
        if blank:
            a = offsets[tok.start[0] - 1] + tok.start[1]
            b = offsets[tok.end[0] - 1] + tok.end[1]
            out[a:b] = ["\n" if c == "\n" else " " for c in text[a:b]]
        if tok.type not in (tokenize.COMMENT, tokenize.NL):
            previous = tok.type
    return "".join(out)


def test_each_default_is_written_once():
    """No module but the schema (and the core's defaults it reads) assigns a setting's default
    as a literal: ``threshold_px: float = 2.0``, ``max_samples=2000``, ``--samples`` ``= 2000``."""
    sources = [p for p in list((ROOT / "flowmotion").rglob("*.py")) + list((ROOT / "cli").rglob("*.py"))
               if p.name not in ("config.py", "defaults.py", "status_policy.py")]
    texts = {p: _code_only(p.read_text()) for p in sources}
    found = []
    for s in SETTINGS:
        if s.default is None or isinstance(s.default, bool) or s.default in (0, 1):
            continue  # None, flags, 0 and 1 (no offset, every frame) are natural defaults, not choices made here
        literal = repr(s.default) if not isinstance(s.default, str) else f"[\"']{re.escape(s.default)}[\"']"
        for name in {s.name, s.column}:
            pattern = re.compile(rf"\b{name}\s*(:\s*[\w\[\], .\"']+)?=\s*{literal if isinstance(s.default, str) else re.escape(literal)}(?![\w.])")
            for path, text in texts.items():
                for m in pattern.finditer(text):
                    line = text[:m.start()].count("\n") + 1
                    found.append(f"{path.relative_to(ROOT)}:{line}: {m.group(0)}")
    assert not found, "defaults written outside flowmotion/config.py:\n" + "\n".join(found)


def test_run_and_batch_have_every_setting_with_the_same_flag_default_help_and_panel():
    run, batch = _options("run"), _options("batch")
    for s in COMMAND_LINE_SETTINGS:
        a, b = run[s.column], batch[s.column]
        assert a.opts == b.opts == [s.cli_flag], s.name
        assert a.secondary_opts == b.secondary_opts == ([s.off_flag] if s.kind == "bool" else []), s.name
        assert a.default == b.default and a.help == b.help, s.name
        assert getattr(a, "rich_help_panel", None) == getattr(b, "rich_help_panel", None) == s.panel, s.name
        assert a.type_descriptor.annotation == b.type_descriptor.annotation, s.name
    # what is not a setting is each command's own: per input (camera, gt, timestamps, masks) or how it runs
    own_run = set(run) - {s.column for s in COMMAND_LINE_SETTINGS}
    own_batch = set(batch) - {s.column for s in COMMAND_LINE_SETTINGS}
    assert own_run == {"input", "camera", "fx", "fy", "cx", "cy", "dist", "hfov", "timestamps", "mask", "out",
                       "overwrite", "gt", "jobs", "preset", "config", "quiet", "verbose"}, own_run
    assert own_batch == {"inputs", "out", "camera", "hfov", "workers", "scheduler", "chunk_pairs", "overwrite",
                         "preset", "config", "quiet", "verbose"}, own_batch


SAMPLE_TEXT = {"int": "7", "float": "3.5", "bool": "true", "size": "320x240", "noise": "0.2", "str": "2x3"}


def test_a_manifest_column_and_a_flag_give_the_same_field():
    """Every setting has a manifest column; its text and the same text on the command line
    (converted by the option's own type) give the same RunOptions value, and the same check
    refuses what is out of range."""
    import enum
    import typing

    run = _options("run")
    assert set(manifest_columns()) == {s.column for s in COMMAND_LINE_SETTINGS}
    for s in COMMAND_LINE_SETTINGS:
        text = s.choices[-1] if s.kind == "choice" else SAMPLE_TEXT[s.kind]
        if s.name == "max_samples":
            text = "4000"
        param = run[s.column]
        annotation = param.type_descriptor.annotation  # what typer converts the text to
        annotation = next((a for a in typing.get_args(annotation) if a is not type(None)), annotation)
        if s.kind == "bool":
            given = True  # a flag given
        elif isinstance(annotation, type) and issubclass(annotation, enum.Enum):
            given = annotation(text)
        else:
            given = annotation(text)
        assert field_value(s, given) == parse_text(s, text), s.name
    with pytest.raises(OptionsError, match=r"samples must be a whole number in \[16, 1e\+07\], got 5"):
        parse_text(setting("max_samples"), "5")
    with pytest.raises(OptionsError, match="no_recording must be true or false"):
        parse_text(setting("recording"), "maybe")
    assert parse_text(setting("recording"), "true") is False  # no_recording = true
    with pytest.raises(OptionsError, match="samples must be a whole number, got '1_000'"):
        parse_text(setting("max_samples"), "1_000")
    with pytest.raises(OptionsError, match="resize 99999999999x2 is out of range"):
        parse_text(setting("resize"), "99999999999x2")


def test_a_manifest_sets_any_setting_per_input(tmp_path):
    from flowmotion.batch import collect_inputs, read_manifest
    from flowmotion.errors import SourceError

    manifest = tmp_path / "inputs.csv"
    manifest.write_text("input,samples,threshold_px,no_recording,fb_check\n"
                        "a.mkv,4000,1.5,true,same\nb.mkv,,,,\n")
    rows = read_manifest(manifest)
    assert rows[0]["settings"] == {"max_samples": 4000, "threshold_px": 1.5, "recording": False, "fb_check": "same"}
    assert "settings" not in rows[1]
    items = collect_inputs([str(manifest)])
    assert items[0].settings["max_samples"] == 4000 and items[1].settings == {}
    manifest.write_text("input,threshold_px\na.mkv,0\n")
    with pytest.raises(SourceError, match=r"line 2: threshold_px must be a number in \(0, 1000\], got 0.0"):
        read_manifest(manifest)


def test_a_config_file_sets_a_run_and_the_command_line_overrides_it(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text('samples = 4000\nfb_check = "same"\nno_recording = true\nresize = "320x240"\n'
                    "smooth_omega_noise = 0.2\n")
    assert settings_from_toml(path) == {"max_samples": 4000, "fb_check": "same", "recording": False,
                                        "resize": (320, 240), "smooth_omega_noise": 0.2}
    path.write_text("[flowmotion]\nthreshold_px = 1.5\n")
    assert settings_from_toml(path) == {"threshold_px": 1.5}
    path.write_text("sampels = 4000\n")
    with pytest.raises(OptionsError, match="unknown setting 'sampels'"):
        settings_from_toml(path)
    path.write_text("samples = 5\n")
    with pytest.raises(OptionsError, match=r"samples must be a whole number in \[16"):
        settings_from_toml(path)
    path.write_text("samples = ")
    with pytest.raises(OptionsError, match="is not TOML"):
        settings_from_toml(path)
    # an empty --config is refused as such (it read as ".", "Is a directory")
    from flowmotion_cli.options import RawSettings

    with pytest.raises(OptionsError, match="--config: an empty path"):
        RawSettings({}, {}, config="").fields()
    with pytest.raises(OptionsError, match="cannot read --config"):  # " " is a file name like any other
        RawSettings({}, {}, config=" ").fields()

    # the command line: --config's values, then the flags given (they win); a bad file is exit 2
    from flowmotion.synth import render_scene, write_scene

    paths = write_scene(render_scene("corridor", n_frames=4, size=(160, 120)), tmp_path / "sc")
    path.write_text('samples = 600\nthreshold_px = 1.5\nno_recording = true\nregions = "none"\n')
    runner = CliRunner()
    res = runner.invoke(app, ["run", str(paths["video"]), "--camera", str(paths["camera"]), "--out",
                              str(tmp_path / "out"), "--config", str(path), "--samples", "500", "-q"])
    assert res.exit_code == 0, res.output
    import json

    settings = json.loads((tmp_path / "out" / "summary.json").read_text())["settings"]
    assert (settings["max_samples"], settings["threshold_px"], settings["recording"]) == (500, 1.5, False)
    assert not (tmp_path / "out" / "recording.rrd").exists()
    path.write_text('gt_match = "index"\n')  # says how to match a ground truth: without --gt, refused as the flag is
    res = runner.invoke(app, ["run", str(paths["video"]), "--camera", str(paths["camera"]), "--out",
                              str(tmp_path / "out2"), "--config", str(path)])
    assert res.exit_code == 2 and "gt_match (--config) needs --gt" in res.output, res.output
    path.write_text("samples = 5\n")
    res = runner.invoke(app, ["run", str(paths["video"]), "--camera", str(paths["camera"]), "--out",
                              str(tmp_path / "out2"), "--config", str(path)])
    assert res.exit_code == 2 and "samples must be a whole number" in res.output
    assert not (tmp_path / "out2").exists()


def test_the_options_table_in_docs_is_current():
    text = (ROOT / "docs" / "cli.md").read_text()
    begin, end = "<!-- options table: python -m flowmotion.config -->\n", "<!-- end of options table -->"
    assert begin in text and end in text, "docs/cli.md has no generated options table"
    current = text.split(begin, 1)[1].split(end, 1)[0]
    assert current == options_table(), "docs/cli.md's options table is stale: python -m flowmotion.config"


def test_the_summary_keeps_every_setting(tmp_path):
    from flowmotion.io.camera import load_camera
    from flowmotion.synth import render_scene, write_scene

    paths = write_scene(render_scene("corridor", n_frames=3, size=(160, 120)), tmp_path / "sc")
    res = fm.run(paths["video"], tmp_path / "out", load_camera(paths["camera"]),
                 fm.RunOptions(recording=False, jobs=1, regions="none"))
    kept = res.summary["settings"]
    for s in SETTINGS:
        assert s.name in kept, s.name


def test_a_registered_method_is_a_choice_of_every_setting_path():
    """A flow method registered at run time is accepted by RunOptions' check, a manifest cell
    and a --config file (the setting reads its registry when it checks), not only at import."""
    from flowmotion.flow import FLOW_METHODS, create_flow, register_flow_method
    from flowmotion.pipeline import validate_options

    with pytest.raises(OptionsError, match="flow must be one of"):
        parse_text(setting("flow"), "my-flow")
    register_flow_method("my-flow", "dense", lambda: create_flow("farneback"))
    try:
        assert parse_text(setting("flow"), "my-flow") == "my-flow"
        validate_options(fm.RunOptions(flow="my-flow"))
    finally:
        del FLOW_METHODS["my-flow"]


def test_a_preset_sets_its_settings_under_a_config_file_and_the_flags(tmp_path):
    """--preset fast|default|accurate: its settings (flowmotion.config.PRESETS, every one a
    setting with a valid value), then a --config file's, then the flags given."""
    import json

    from flowmotion.config import PRESETS
    from flowmotion.synth import render_scene, write_scene

    for name, values in PRESETS.items():
        for key, value in values.items():
            from flowmotion.config import check

            check(setting(key), value)
    assert set(PRESETS) == {"fast", "default", "accurate"} and PRESETS["default"] == {}
    paths = write_scene(render_scene("corridor", n_frames=4, size=(160, 120)), tmp_path / "sc")
    config = tmp_path / "run.toml"
    config.write_text("samples = 1500\n")
    runner = CliRunner()

    def settings_of(*args, recording="--no-recording"):
        out = tmp_path / f"out{len(list(tmp_path.iterdir()))}"
        res = runner.invoke(app, ["run", str(paths["video"]), "--camera", str(paths["camera"]), "--out", str(out),
                                  *([recording] if recording else []), "-q", *args])
        assert res.exit_code == 0, res.output
        summary = json.loads((out / "summary.json").read_text())
        settings = summary["settings"]
        assert settings["recording"] == (out / "recording.rrd").is_file()  # what ran, not only what was said
        origin = summary["settings_origin"]  # where they came from, said
        assert origin["preset"] == (args[args.index("--preset") + 1] if "--preset" in args else None)
        assert origin["config"] == (str(config.resolve()) if "--config" in args else None)
        return settings

    fast = settings_of("--preset", "fast")
    assert (fast["prewarp"], fast["max_samples"], fast["regions"]) == ("off", 1000, "none")
    assert settings_of("--preset", "fast", "--config", str(config))["max_samples"] == 1500
    both = settings_of("--preset", "accurate", "--config", str(config), "--samples", "700")
    assert (both["fb_check"], both["max_samples"]) == ("same", 700)
    config.write_text("smooth = true\nno_recording = true\n")  # a flag's opposite undoes a file's flag
    from_file = settings_of("--config", str(config), recording=None)  # the file alone: smoothing on, no recording
    assert (from_file["smooth"], from_file["recording"]) == (True, False)
    undone = settings_of("--config", str(config), "--no-smooth", recording=None)
    assert (undone["smooth"], undone["recording"]) == (False, False)
    redone = settings_of("--config", str(config), "--recording", recording=None)
    assert (redone["smooth"], redone["recording"]) == (True, True)
    res = runner.invoke(app, ["run", str(paths["video"]), "--preset", "fastest"])
    assert res.exit_code == 2 and "fastest" in res.output
