"""Reading a user's text file (ground truth, timestamps, logs) with one clear error."""

from __future__ import annotations

from pathlib import Path

__all__ = ["read_text", "MAX_TEXT_BYTES"]

MAX_TEXT_BYTES = 512 * 2**20  # a ground truth, timestamps or log file larger than this is a mistake


def read_text(path, error: type, what: str) -> str:
    """The UTF-8 text of ``path``; ``error`` (a flowmotion.errors type) naming the file for a
    file that is missing, a folder, unreadable or not text. ``what`` says what the file
    should hold (e.g. ``"TUM: t tx ty tz qx qy qz qw per line"``)."""
    path = Path(path)
    if path.exists() and not path.is_dir() and not path.is_file():
        raise error(f"{path} is not a regular file (a pipe or a device?); give a file ({what})")
    try:
        if path.is_file() and path.stat().st_size > MAX_TEXT_BYTES:
            raise error(f"{path} is {path.stat().st_size / 2**20:.0f} MiB: too large for {what}")
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"file not found: {path}") from None
    except IsADirectoryError:
        raise error(f"{path} is a folder, not a file ({what})") from None
    except UnicodeDecodeError:
        raise error(f"{path}: not a text file ({what})") from None
    except OSError as exc:
        if isinstance(exc, error):
            raise
        raise error(f"cannot read {path}: {exc.strerror or exc}") from None
