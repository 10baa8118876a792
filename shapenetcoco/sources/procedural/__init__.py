"""Procedural cars, chairs and airplanes: the embedded default dataset source.

When no ShapeNet copy is available, the pipeline renders these deterministic,
textured stand-ins instead. Every model is built from simple closed parts
(boxes, beams, cylinders, lofts through cross-section rings, airfoils) in
ShapeNetCore v2's canonical frame:

* +Y is up, the object's front faces -Z, the object's right is +X;
* the bounding box is centred on the origin and its diagonal is 1 (like
  ShapeNetCore's normalisation), so proportions, not sizes, are what vary.

A model is fully determined by ``(category, index, seed)``: the random
generator is seeded from sha256("category/seed/index"), so the same arguments
give bit-identical arrays and byte-identical OBJ / MTL / PNG files.

Parts may interpenetrate, as in real ShapeNet meshes, but each part on its own
is a closed, consistently wound triangle mesh with outward normals (CCW seen
from outside). Parts that share a material (the four legs of a chair, the four
wheels of a car) share one tile of the model's single texture atlas.

Texture layout inside one tile (tile-local UV, v up): the side surface of a
part (around x along) uses ``[0, 1] x [0, 0.48]``, its start cap
``[0, 0.48] x [0.52, 1]`` and its end cap ``[0.52, 1] x [0.52, 1]``. Tiles are
inset by a few pixels inside the atlas so bilinear sampling stays in the tile.

UVs follow the OBJ / OpenGL convention: ``(0, 0)`` is the bottom-left corner
of the texture image, ``v`` grows upwards (image row 0 is ``v = 1``).

Modules:

* ``mesh``: the ``Part`` / ``ProceduralModel`` data types, lofting and the
  closed primitives (cylinder, beam, box, lifting surface, mirror), the
  normalisation and the texture-atlas assembly;
* ``paint``: texture tiles, value noise and the pattern painters;
* ``objfile``: the OBJ / MTL / texture writer and the closedness check;
* ``car``, ``chair``, ``airplane``: one category builder each, with its
  materials.

Pure Python + numpy + pillow; never imports ``bpy``.
"""

from __future__ import annotations

import hashlib
import operator
from typing import Callable

import numpy as np

from .airplane import _build_airplane
from .car import _build_car
from .chair import _build_chair
from .mesh import Part, ProceduralModel, _assemble, _normalise
from .mesh import ATLAS_SIZE, TILE_PAD_PX, beam, box, cylinder, lifting_surface  # noqa: F401  (kept importable)
from .objfile import is_closed_oriented, write_obj

__all__ = [
    "PROCEDURAL_CATEGORIES",
    "ProceduralModel",
    "Part",
    "model_id",
    "generate",
    "generate_parts",
    "write_obj",
    "is_closed_oriented",
]

PROCEDURAL_CATEGORIES = ("cars", "chairs", "airplanes")


def _key(category: str, index: int, seed: int) -> str:
    if category not in PROCEDURAL_CATEGORIES:
        raise ValueError(
            f"unknown procedural category {category!r}; expected one of {PROCEDURAL_CATEGORIES}"
        )
    return f"{category}/{operator.index(seed)}/{operator.index(index)}"


def model_id(category: str, index: int, seed: int) -> str:
    """Stable, filesystem-safe id: ``"proc-"`` + 16 hex chars of sha256("category/seed/index")."""
    digest = hashlib.sha256(_key(category, index, seed).encode("ascii")).hexdigest()
    return "proc-" + digest[:16]


def _rng(category: str, index: int, seed: int) -> np.random.Generator:
    digest = hashlib.sha256(_key(category, index, seed).encode("ascii")).digest()
    return np.random.default_rng(int.from_bytes(digest, "little"))


def generate_parts(category: str, index: int, seed: int) -> tuple[list[Part], dict[str, Callable]]:
    """The normalised parts of one model and its material painters.

    Returns ``(parts, materials)``: parts already in the final frame (bbox
    centred, diagonal 1) with tile-local UVs; ``materials`` maps a material
    name to ``painter(tile_px, pad_px) -> (tile_px, tile_px, 3) float`` image.
    Deterministic in (category, index, seed).
    """
    rng = _rng(category, index, seed)
    builder = {"cars": _build_car, "chairs": _build_chair, "airplanes": _build_airplane}[category]
    parts, materials = builder(rng)
    return _normalise(parts), materials


def generate(category: str, index: int, seed: int) -> ProceduralModel:
    """Generate one textured model; same arguments give bit-identical arrays.

    Raises ValueError for a category not in PROCEDURAL_CATEGORIES.
    """
    mid = model_id(category, index, seed)
    parts, materials = generate_parts(category, index, seed)
    return _assemble(category, mid, parts, materials)
