"""The one reader of JSON files a user gives or a dataset holds: bounded in size and depth,
checked for the expected top-level type, with one clear message for each way it can be wrong.

Every message names the file: unreadable (the OS's reason), over its size limit, not UTF-8,
not valid JSON (line and column), nested deeper than :data:`MAX_DEPTH`, or not the JSON type
the reader expects. The caller chooses the exception class (a ``UserError`` of its own), so
the CLI prints it as one line.
"""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

from ..errors import UserError

MAX_DEPTH = 64  # nesting levels; the deepest file of ours or COCO's needs 5
MB = 1 << 20
LIMITS = {  # bytes, by what the file is
    "dataset": 64 * MB,        # dataset.json: a config, versions and counts
    "table": 16 * MB,          # --categories-file, LICENSES.json, BOP models_info.json
    "annotations": 4096 * MB,  # --coco-annotations (instances_train2017.json is 448 MB)
}
# kinds whose parsed value is also walked for MAX_DEPTH; the COCO annotations are not (the walk
# costs a third of the parse there): the parser's own recursion bound caps their depth, and
# their reader checks every entry's shape
WALKED = {"dataset", "table"}


def _size(n: int) -> str:
    return f"{n / MB:.0f} MB" if n >= MB else f"{n} bytes"


class JsonFileError(UserError, ValueError):
    """A JSON file that cannot be read: the message names the file and what is wrong."""


def depth(value) -> int:
    """Nesting depth of a parsed JSON value (a scalar 0, ``[]`` 1), without recursion; it stops
    counting past :data:`MAX_DEPTH`. Only containers are visited (the scalars are most of a
    large file)."""
    if not isinstance(value, (dict, list)):
        return 0
    deepest, todo = 1, [(value, 1)]
    while todo:
        item, level = todo.pop()
        inner = [c for c in (item.values() if isinstance(item, dict) else item) if isinstance(c, (dict, list))]
        if inner:
            if level + 1 > MAX_DEPTH:
                return level + 1
            deepest = max(deepest, level + 1)
            todo.extend((child, level + 1) for child in inner)
    return deepest


def parse_json(text: str | bytes, where: str, error: type[Exception] = JsonFileError, expect: type | None = None,
               walk: bool = True):
    """The JSON value of ``text`` (read from ``where``), checked as :func:`read_json` checks a file
    (``walk``: also for :data:`MAX_DEPTH`)."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise error(f"{where}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    except UnicodeDecodeError:
        raise error(f"{where}: not UTF-8 text") from None
    except RecursionError:
        raise error(f"{where}: nested deeper than {MAX_DEPTH} levels") from None
    if walk and depth(value) > MAX_DEPTH:
        raise error(f"{where}: nested deeper than {MAX_DEPTH} levels")
    if expect is not None and not isinstance(value, expect):
        names = {dict: "object", list: "list", str: "string", int: "number", float: "number", bool: "boolean"}
        raise error(f"{where}: expected a JSON {names.get(expect, expect.__name__)}, "
                    f"got a {names.get(type(value), 'null' if value is None else type(value).__name__)}")
    return value


def read_json(path: str | Path, error: type[Exception] = JsonFileError, *, expect: type | None = None,
              limit: str = "table"):
    """The parsed contents of the UTF-8 JSON file ``path``, at most ``LIMITS[limit]`` bytes and
    :data:`MAX_DEPTH` levels deep, of type ``expect`` when given. Raises ``error`` naming the
    file and what is wrong."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)  # a FIFO opens without waiting for a writer
    except OSError as exc:
        raise error(f"{path} cannot be read ({exc.strerror or exc})") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise error(f"{path} is not a regular file")
        if info.st_size > LIMITS[limit]:
            raise error(f"{path}: {_size(info.st_size)}, over the {_size(LIMITS[limit])} a file of its kind "
                        "may take")
        chunks, size = [], 0
        while block := os.read(fd, 1 << 20):
            chunks.append(block)
            size += len(block)
            if size > LIMITS[limit]:  # grew while being read
                raise error(f"{path}: over the {_size(LIMITS[limit])} a file of its kind may take")
        data = b"".join(chunks)
    except OSError as exc:
        raise error(f"{path} cannot be read ({exc.strerror or exc})") from None
    finally:
        os.close(fd)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise error(f"{path}: not UTF-8 text") from None
    return parse_json(text, str(path), error, expect, walk=limit in WALKED)
