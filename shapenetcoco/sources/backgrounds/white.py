"""The plain white background (ShapeNetPlain)."""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from .base import BackgroundSource, _check_kind, _check_size


class White(BackgroundSource):
    """Plain white background (ShapeNetPlain).  Consumes no random numbers;
    specs are ``{"kind": "white"}``; images are all ones (linear)."""

    kind = "white"
    root = None

    def describe(self) -> dict:
        return {"kind": self.kind, "root": None, "n_images": 1}

    def __len__(self) -> int:
        return 1

    def choose(self, rng: np.random.Generator, width: int | None = None, height: int | None = None,
               intrinsics: Any = None) -> dict:
        return {"kind": self.kind}

    def load(self, spec: Mapping[str, Any], width: int, height: int) -> np.ndarray:
        """``(height, width, 3)`` float32 ones."""
        _check_kind(spec, self.kind)
        width, height = _check_size(width, height)
        return np.ones((height, width, 3), dtype=np.float32)
