"""Read a JSON file a user gave, with one clear message for each way it can be wrong."""

from __future__ import annotations

import json
from pathlib import Path

from ..errors import UserError


class JsonFileError(UserError, ValueError):
    """A JSON file that cannot be read: the message names the file and what is wrong."""


def read_json(path: str | Path, error: type[Exception] = JsonFileError):
    """The parsed contents of the UTF-8 JSON file ``path``. Raises ``error`` naming the file
    and what is wrong: unreadable (with the OS's reason), not UTF-8, or not valid JSON (line
    and column)."""
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise error(f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    except UnicodeDecodeError:
        raise error(f"{path}: not UTF-8 text") from None
    except OSError as exc:
        raise error(f"{path} cannot be read ({exc.strerror or exc})") from None
