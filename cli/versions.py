"""What ``flowmotion version`` prints, without importing typer or any numerics: the launcher
answers ``flowmotion version`` / ``--version`` from here before the command line is built
(typer and its rich and pydantic take most of a bare start-up), and the Typer command prints
the same."""

from __future__ import annotations

import json
import platform

# distributions reported beside flowmotion's own version
DEPENDENCIES = (("numpy", "numpy"), ("scipy", "scipy"), ("numba", "numba"), ("opencv", "opencv-contrib-python-headless"),
                ("rerun", "rerun-sdk"), ("typer", "typer"))


def version_data() -> dict:
    """flowmotion's version, Python's and the installed dependencies' (a missing one is left out)."""
    from importlib import metadata

    import flowmotion

    data = {"flowmotion": flowmotion.__version__, "python": platform.python_version()}
    for key, dist in DEPENDENCIES:
        try:
            data[key] = metadata.version(dist)
        except metadata.PackageNotFoundError:  # pragma: no cover - e.g. another OpenCV wheel
            pass
    return data


def version_text(as_json: bool) -> str:
    data = version_data()
    if as_json:
        return json.dumps(data)
    return "\n".join(f"{key:11s} {value}" for key, value in data.items())


def short_version() -> str:
    import flowmotion

    return f"flowmotion {flowmotion.__version__}"


def answer(argv: list) -> "str | None":
    """The output of ``flowmotion ARGV`` when it only asks for the version, else None."""
    if argv in (["--version"],):
        return short_version()
    if argv in (["version"], ["version", "--json"]):
        return version_text(as_json=len(argv) == 2)
    return None
