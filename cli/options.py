"""The options of ``flowmotion run`` and ``flowmotion batch`` that set a run's settings,
generated from :data:`flowmotion.config.SETTINGS`: both commands have the same flags, defaults,
checks and help panels, and a setting added to the schema is an option of both.

:func:`with_settings` appends one typer option per setting to a command's own parameters
(its signature is what typer reads) and hands the command the values as RunOptions fields,
converted (a choice's value, ``--resize WxH`` as a pair, ``--no-recording`` as
``recording=False``, a smoothing noise as a number or ``auto``): ``settings`` (dict), with
``given`` (the fields given on the command line, not defaulted).

Ranges are not typer's: every value is checked by :func:`flowmotion.config.check` (through
:func:`flowmotion.pipeline.validate_options`), the one check the library applies too.
"""

from __future__ import annotations

import functools
import inspect
from enum import Enum
from typing import Annotated, Optional

import typer

import typer.models

from flowmotion.config import PANELS, PRESETS, SETTINGS, Setting, parse_text

COMMAND_LINE_SETTINGS = tuple(s for s in SETTINGS if s.command_line)


def one_of(text: str, names) -> str:
    """An option's help with its choices (shown here, where the text wraps between words)."""
    return f"{text.rstrip('.')}. One of: {', '.join(names)}."


def choices_enum(name: str, values) -> type:
    """An Enum of the choices of an option: typer lists them in --help and refuses anything
    else before any work."""
    return Enum(name, {v: v for v in values}, type=str)


_ENUMS = {s.name: choices_enum("".join(p.title() for p in s.name.split("_")) + "Choice", s.choices)
          for s in COMMAND_LINE_SETTINGS if s.kind == "choice"}


def _parameter(s: Setting) -> inspect.Parameter:
    """The typer parameter of setting ``s`` (named by its manifest column: ``samples``,
    ``no_recording``)."""
    if s.kind == "bool":
        annotation, default = bool, (not s.default) if s.inverted else s.default
        option = typer.Option(f"{s.cli_flag}/{s.off_flag}", rich_help_panel=s.panel, metavar="", show_default=False,
                              help=f"{s.help.rstrip('.')}; {s.off_flag} undoes it over a --config file or a preset.")
    elif s.kind == "choice":
        enum = _ENUMS[s.name]
        annotation, default = enum, enum(s.default)
        option = typer.Option(s.cli_flag, metavar=s.unit, rich_help_panel=s.panel, help=one_of(s.help, s.choices))
    elif s.kind in ("int", "float"):
        kind = int if s.kind == "int" else float
        annotation, default = (Optional[kind] if s.default is None else kind), s.default
        option = typer.Option(s.cli_flag, metavar=s.unit, rich_help_panel=s.panel, help=s.help,
                              show_default=s.default is not None)
    else:  # str, size, noise: text, parsed and checked by the schema; a noise unset is the library's default
        shown = s.default is not None and s.kind != "noise"
        annotation, default = Optional[str], str(s.default) if shown else None
        option = typer.Option(s.cli_flag, metavar=s.unit, rich_help_panel=s.panel, show_default=shown,
                              help=s.help + (f" (default: {s.default})" if s.kind == "noise" else ""))
    return inspect.Parameter(s.column, inspect.Parameter.KEYWORD_ONLY, default=default,
                             annotation=Annotated[annotation, option])


def field_value(s: Setting, value):
    """A typer value of setting ``s`` as its RunOptions field's value (text parsed by
    :func:`flowmotion.config.parse_text`, which raises OptionsError)."""
    if s.kind == "choice":
        return value.value if isinstance(value, Enum) else value
    if s.kind == "bool":
        return (not value) if s.inverted else bool(value)
    if s.kind in ("size", "noise"):
        return None if value is None else parse_text(s, value, s.cli_flag)
    return value


def _panel(p: inspect.Parameter) -> Optional[str]:
    extras = getattr(p.annotation, "__metadata__", ())
    return next((getattr(e, "rich_help_panel", None) for e in extras if isinstance(e, typer.models.OptionInfo)), None)


def _in_panel_order(parameters: list) -> list:
    """Arguments first, then the options panel by panel (:data:`flowmotion.config.PANELS`,
    then the command's own panels as they come), each panel's options in their order."""
    def key(item):
        k, p = item
        panel = _panel(p)
        if panel is None:
            return (0 if not _is_option(p) else len(PANELS) + 1, k)
        return (1 + PANELS.index(panel) if panel in PANELS else len(PANELS) + 1, k)

    return [p for _, p in sorted(enumerate(parameters), key=key)]


def _is_option(p: inspect.Parameter) -> bool:
    return any(isinstance(e, typer.models.OptionInfo) for e in getattr(p.annotation, "__metadata__", ()))


def with_settings(command):
    """Give ``command`` an option per command-line setting; it is called with ``settings``
    (RunOptions fields, converted; a value that cannot be converted raises OptionsError
    there, for the command to report) and ``given`` (the fields given on the command line)
    instead of them."""
    signature = inspect.signature(command, eval_str=True)  # the command module's names
    own = [p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in signature.parameters.values()
           if p.name not in ("settings", "given")]
    parameters = _in_panel_order(own + [_parameter(s) for s in COMMAND_LINE_SETTINGS] + [_PRESET, _CONFIG])
    columns = {s.column: s for s in COMMAND_LINE_SETTINGS}

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        ctx = kwargs.get("ctx") or next((a for a in args if isinstance(a, typer.Context)), None)
        raw = {column: kwargs.pop(column) for column in list(kwargs) if column in columns}
        config = kwargs.pop("config", None)
        preset = kwargs.pop("preset", None)
        given = {columns[c].name for c in raw if ctx is not None and
                 getattr(ctx.get_parameter_source(c), "name", "DEFAULT") != "DEFAULT"}
        return command(*args, settings=RawSettings(raw, columns, given, config,
                                                   None if preset is None else preset.value), given=given, **kwargs)

    wrapper.__signature__ = signature.replace(parameters=parameters)
    wrapper.__annotations__ = {p.name: p.annotation for p in parameters}
    del wrapper.__wrapped__  # typer must read the signature above, not the command's
    return wrapper


class RawSettings:
    """The command line's values of the settings and its ``--config`` file, as RunOptions
    fields on :meth:`fields`: a flag given wins, then the file's value, then the default (the
    file is read and every value converted there, where OptionsError can be reported by the
    command)."""

    def __init__(self, raw: dict, columns: dict, given=frozenset(), config=None, preset: Optional[str] = None):
        self._raw, self._columns, self._given, self.config = raw, columns, set(given), config
        self.preset = preset
        self.from_config: set = set()  # the fields the --config file or the preset set (and no flag overrode)

    def origin(self) -> Optional[dict]:
        """Where the settings came from besides the flags (summary.json's ``settings_origin``):
        the preset's name and the --config file's absolute path; None without either."""
        import os

        if self.preset is None and self.config is None:
            return None
        return {"preset": self.preset, "config": None if self.config is None else os.path.abspath(self.config)}

    def fields(self) -> dict:
        out = {self._columns[c].name: field_value(self._columns[c], v) for c, v in self._raw.items()}
        if self.preset is not None:
            from flowmotion.config import PRESETS

            from_preset = {k: v for k, v in PRESETS[self.preset].items() if k not in self._given}
            out.update(from_preset)
            self.from_config = set(from_preset)
        if self.config is not None:
            from flowmotion.config import settings_from_toml
            from flowmotion.errors import OptionsError

            if str(self.config) == "":
                raise OptionsError("--config: an empty path (give a TOML file)")

            from_file = {k: v for k, v in settings_from_toml(self.config).items() if k not in self._given}
            out.update(from_file)
            self.from_config |= set(from_file)
        return out


CONTROL_PANEL = "Run control"
PresetChoice = choices_enum("PresetChoice", tuple(PRESETS))
_PRESET = inspect.Parameter(
    "preset", inspect.Parameter.KEYWORD_ONLY, default=None,
    annotation=Annotated[Optional[PresetChoice], typer.Option(
        "--preset", metavar="NAME", rich_help_panel=CONTROL_PANEL, show_default=False,
        help=one_of("Named settings, each a measured trade of speed and accuracy (docs/presets.md); --config "
                    "and the options given win over it", tuple(PRESETS)))])
_CONFIG = inspect.Parameter(
    "config", inspect.Parameter.KEYWORD_ONLY, default=None,
    annotation=Annotated[Optional[str], typer.Option(  # str: Path("") would read as "." (a directory)
        "--config", metavar="FILE.toml", rich_help_panel=CONTROL_PANEL,
        help="Settings from a TOML file (keys: the options' names with underscores, e.g. samples = 4000; "
             "docs/cli.md); options given on the command line win.")])
