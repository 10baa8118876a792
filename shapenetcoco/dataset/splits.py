"""Train / val / test splits by shape.

Hash splits are stable: a model's split depends only on its key
("<synset>/<model_id>") and the fractions, so adding models never moves
existing ones.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from ..errors import UserError
from .contract import SPLITS


class SplitError(UserError, ValueError):
    pass


def parse_fractions(text: str) -> tuple[float, float, float]:
    """"0.8,0.1,0.1" -> (0.8, 0.1, 0.1); must be 3 non-negative numbers summing to 1."""
    try:
        values = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise SplitError(f"--split {text!r}: expected three numbers like 0.8,0.1,0.1") from None
    if len(values) != 3 or not all(0 <= v <= 1 for v in values) or not abs(sum(values) - 1.0) <= 1e-6:
        raise SplitError(f"--split {text!r}: expected three non-negative fractions summing to 1")
    return values  # type: ignore[return-value]


def hash_unit(key: str) -> float:
    """A number in [0, 1) fixed by ``key``."""
    return int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "big") / 2**64


def assign_by_hash(keys, fractions) -> dict[str, str]:
    """key -> split name."""
    bounds = [fractions[0], fractions[0] + fractions[1]]
    out = {}
    for key in keys:
        u = hash_unit(key)
        out[key] = SPLITS[0] if u < bounds[0] else SPLITS[1] if u < bounds[1] else SPLITS[2]
    return out


def _same_model(key: str, mapping: dict[str, str], full_of: dict[str, list[str]]) -> list[str]:
    """The ids already read that name the model of ``key`` another way: for a full key
    "<synset>/<model_id>", its bare "<model_id>"; for a bare id, the full keys ending in it."""
    if "/" in key:
        bare = key.split("/", 1)[1]
        return [bare] if bare in mapping else []
    return full_of.get(key, [])


def read_split_file(path: Path) -> dict[str, str]:
    """A split file: lines "<split> <synset>/<model_id>" or sections "[train]" then ids.

    Ids may be given as "<model_id>" alone (matched in any synset) or with their synset. A model
    in two splits, under one id or under its bare id and its full key, is a SplitError naming
    both lines.
    """
    mapping: dict[str, str] = {}
    line_of: dict[str, int] = {}
    full_of: dict[str, list[str]] = {}  # bare model id -> the full keys read with it
    current = None
    for n, raw in enumerate(Path(path).read_text().splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        if line.startswith("[") and line.endswith("]"):
            current = line[1:-1].strip()
            if current not in SPLITS:
                raise SplitError(f"{path}:{n}: unknown split {current!r} (expected {', '.join(SPLITS)})")
            continue
        parts = line.split()
        if len(parts) == 2 and parts[0] in SPLITS:
            split, key = parts
        elif len(parts) == 1 and current:
            split, key = current, parts[0]
        else:
            raise SplitError(f"{path}:{n}: expected '<split> <id>' or an id under [train]/[val]/[test]")
        if ".." in key.split("/") or key.startswith("/"):
            raise SplitError(f"{path}:{n}: id {key!r} is not a plain id")
        if key in mapping and mapping[key] != split:
            raise SplitError(f"{path}:{n}: {key} listed in both {mapping[key]} and {split}")
        for other in _same_model(key, mapping, full_of):
            if mapping[other] != split:
                raise SplitError(f"{path}:{n}: {key} ({split}) is the model that line {line_of[other]} lists "
                                 f"as {other} ({mapping[other]}); list it in one split")
        mapping[key] = split
        line_of.setdefault(key, n)
        if "/" in key:
            full_of.setdefault(key.split("/", 1)[1], []).append(key)
    return mapping


def assign_from_file(keys, mapping: dict[str, str]) -> dict[str, str]:
    """key -> split for keys named in the split file (by full key or bare model id)."""
    out = {}
    for key in keys:
        split = mapping.get(key) or mapping.get(key.split("/", 1)[1])
        if split:
            out[key] = split
    return out


def shard_of(key: str, count: int) -> int:
    """The shard (0 <= shard < count) of an instance: stable, independent of the split."""
    import hashlib as _h

    return int.from_bytes(_h.sha256(f"shard/{key}".encode()).digest()[:8], "big") % count
