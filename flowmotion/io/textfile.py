"""Reading a user's text file (ground truth, timestamps, logs) with one clear error."""

from __future__ import annotations

from pathlib import Path

__all__ = ["read_text"]


def read_text(path, error: type, what: str) -> str:
    """The UTF-8 text of ``path``; ``error`` (a flowmotion.errors type) naming the file for a
    file that is missing, a folder, unreadable or not text. ``what`` says what the file
    should hold (e.g. ``"TUM: t tx ty tz qx qy qz qw per line"``)."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"file not found: {path}") from None
    except IsADirectoryError:
        raise error(f"{path} is a folder, not a file ({what})") from None
    except UnicodeDecodeError:
        raise error(f"{path}: not a text file ({what})") from None
    except OSError as exc:
        raise error(f"cannot read {path}: {exc.strerror or exc}") from None
