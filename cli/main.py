"""The ``flowmotion`` command: a thin layer over the library API.

Exit codes (docs/cli.md): 0 success, 1 runtime failure, 2 bad usage or bad input.
"""

from __future__ import annotations

import json
import platform
from typing import Annotated

import typer

import flowmotion

app = typer.Typer(
    name="flowmotion",
    help="Camera motion (angular velocity and heading) from optical flow.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.command()
def version(
    as_json: Annotated[bool, typer.Option("--json", help="Print machine-readable JSON.")] = False,
) -> None:
    """Print flowmotion's version and the versions of its numerical dependencies."""
    import numpy
    import scipy

    info = {
        "flowmotion": flowmotion.__version__,
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
    }
    if as_json:
        typer.echo(json.dumps(info))
    else:
        for key, value in info.items():
            typer.echo(f"{key:11s} {value}")


@app.callback()
def main() -> None:
    """flowmotion: camera angular velocity and heading from video."""


if __name__ == "__main__":  # pragma: no cover
    app()
