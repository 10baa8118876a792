"""Tests for the procedural car / chair / airplane source (shapenetcoco.sources.procedural)."""

from __future__ import annotations

import re

import numpy as np
import pytest
import trimesh

from shapenetcoco.sources import procedural as P

CATS = P.PROCEDURAL_CATEGORIES


def _extent(vertices: np.ndarray) -> np.ndarray:
    return vertices.max(axis=0) - vertices.min(axis=0)


def _parts(category: str, index: int, seed: int = 0) -> dict[str, P.Part]:
    return {p.name: p for p in P.generate_parts(category, index, seed)[0]}


def _verts(parts, prefix: str | tuple[str, ...]) -> np.ndarray:
    return np.concatenate([p.vertices for n, p in parts.items() if n.startswith(prefix)])


# ---------------------------------------------------------------- ids and arguments

def test_model_id_format_and_uniqueness():
    ids = {P.model_id(c, i, s) for c in CATS for i in range(30) for s in (0, 1, 12345)}
    assert len(ids) == len(CATS) * 30 * 3
    for mid in ids:
        assert re.fullmatch(r"proc-[0-9a-f]{16}", mid)
    assert P.model_id("cars", 3, 7) == P.model_id("cars", np.int64(3), np.int64(7))
    assert P.generate("chairs", 2, 5).model_id == P.model_id("chairs", 2, 5)


def test_unknown_category_raises_value_error():
    with pytest.raises(ValueError, match="unknown procedural category"):
        P.generate("tables", 0, 0)
    with pytest.raises(ValueError):
        P.model_id("car", 0, 0)


# ---------------------------------------------------------------- determinism

@pytest.mark.parametrize("category", CATS)
def test_deterministic_and_distinct(category):
    a, b = P.generate(category, 4, 11), P.generate(category, 4, 11)
    for name in ("vertices", "faces", "uvs", "texture"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and np.array_equal(x, y), name
    assert a.parts == b.parts and a.model_id == b.model_id
    for other in (P.generate(category, 5, 11), P.generate(category, 4, 12)):
        assert other.model_id != a.model_id
        same_shape = other.vertices.shape == a.vertices.shape
        assert not (same_shape and np.array_equal(other.vertices, a.vertices))
        assert not np.array_equal(other.texture, a.texture)


# ---------------------------------------------------------------- mesh validity

@pytest.mark.parametrize("category", CATS)
def test_arrays_are_valid(category):
    for index in range(6):
        m = P.generate(category, index, 3)
        assert m.category == category
        assert m.vertices.dtype == np.float64 and m.vertices.ndim == 2 and m.vertices.shape[1] == 3
        assert m.faces.dtype == np.int64 and m.faces.shape[1] == 3
        assert m.uvs.dtype == np.float64 and m.uvs.shape == (len(m.faces), 3, 2)
        assert m.texture.dtype == np.uint8 and m.texture.shape == (P.ATLAS_SIZE, P.ATLAS_SIZE, 3)
        assert np.isfinite(m.vertices).all() and np.isfinite(m.uvs).all()
        assert m.faces.min() >= 0 and m.faces.max() < len(m.vertices)
        assert np.unique(m.faces).size == len(m.vertices)  # no unused vertices
        assert m.uvs.min() >= 0.0 and m.uvs.max() <= 1.0
        v = m.vertices[m.faces]
        area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
        assert area.min() > 1e-9, "degenerate face"
        assert len(set(m.parts)) == len(m.parts) and all(m.parts)
        assert not m.vertices.flags.writeable
        # ShapeNet-style normalisation: bbox centred at the origin with unit diagonal.
        lo, hi = m.vertices.min(axis=0), m.vertices.max(axis=0)
        assert np.allclose((lo + hi) / 2, 0.0, atol=1e-12)
        assert np.isclose(np.linalg.norm(hi - lo), 1.0)


@pytest.mark.parametrize("category", CATS)
def test_every_part_is_closed_with_outward_normals(category):
    for index in range(8):
        for part in P.generate_parts(category, index, 1)[0]:
            assert P.is_closed_oriented(part.faces), part.name
            v, f = part.vertices, part.faces
            volume = np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6.0
            assert volume > 0, f"{part.name} is inside out"
            if index < 2:
                tm = trimesh.Trimesh(v, f, process=False)
                assert tm.is_watertight and tm.is_winding_consistent, part.name


def test_is_closed_oriented_detects_problems():
    tet = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    assert P.is_closed_oriented(tet)
    assert not P.is_closed_oriented(tet[:3])                      # hole
    flipped = tet.copy()
    flipped[0] = flipped[0][::-1]
    assert not P.is_closed_oriented(flipped)                     # inconsistent winding


@pytest.mark.parametrize("category", CATS)
def test_each_part_uses_one_inset_tile_with_a_pattern(category):
    m = P.generate(category, 2, 0)
    parts = P.generate_parts(category, 2, 0)[0]
    assert m.parts == tuple(p.name for p in parts)
    grid = 2 if len({p.material for p in parts}) <= 4 else 4
    tile = P.ATLAS_SIZE // grid
    px = m.uvs * P.ATLAS_SIZE
    start = 0
    for part in parts:
        uv = px[start:start + len(part.faces)].reshape(-1, 2)
        start += len(part.faces)
        lo, hi = uv.min(axis=0), uv.max(axis=0)
        cell = np.floor(lo / tile)
        assert (np.floor(hi / tile) == cell).all(), f"{part.name} UVs span several tiles"
        # Inset at least 2 px from the tile border, so bilinear sampling stays inside.
        assert (lo - cell * tile >= 2.0).all() and ((cell + 1) * tile - hi >= 2.0).all(), part.name
        # The tile has a visible pattern, not a flat colour.
        col0, row0 = int(cell[0]) * tile, P.ATLAS_SIZE - (int(cell[1]) + 1) * tile
        img = m.texture[row0:row0 + tile, col0:col0 + tile].astype(float)
        assert img.std(axis=(0, 1)).max() > 3.0, part.name
    assert start == len(m.faces)


# ---------------------------------------------------------------- frame conventions

def test_car_conventions():
    for index in range(20):
        parts = _parts("cars", index)
        allv = _verts(parts, "")
        ext = _extent(allv)
        assert ext[2] > ext[0] and ext[2] > ext[1], "car length must run along Z"
        wheels = _verts(parts, "wheel_")
        assert abs(wheels[:, 1].min() - allv[:, 1].min()) < 1e-12, "wheels touch the lowest Y"
        assert sum(n.startswith("wheel_") for n in parts) == 4
        # Front is -Z: headlights in front of the tail lights; cabin above the body's middle.
        assert _verts(parts, "headlight_")[:, 2].mean() < _verts(parts, "taillight_")[:, 2].mean()
        assert parts["cabin"].vertices[:, 1].max() > parts["body"].vertices[:, 1].max()


def test_airplane_conventions():
    for index in range(20):
        parts = _parts("airplanes", index)
        allv = _verts(parts, "")
        ext = _extent(allv)
        assert ext[0] > ext[2] and ext[0] > ext[1], "wingspan (X) must be the largest extent"
        fus = parts["fuselage"].vertices
        assert fus[:, 2].argmin() != fus[:, 2].argmax()
        nose_z, tail_z = fus[:, 2].min(), fus[:, 2].max()
        # The wings sit in front of the tail; the fin points up (+Y); right wing at +X.
        wing_z = parts["wing_right"].vertices[:, 2].min()
        assert nose_z < wing_z < parts["vtail"].vertices[:, 2].min() < tail_z + 0.1
        assert parts["vtail"].vertices[:, 1].max() > fus[:, 1].max()
        assert parts["wing_right"].vertices[:, 0].mean() > 0 > parts["wing_left"].vertices[:, 0].mean()
        assert parts["htail_right"].vertices[:, 0].mean() > 0


def test_chair_conventions():
    for index in range(20):
        parts = _parts("chairs", index)
        seat = parts["seat"].vertices
        back = _verts(parts, ("back_panel", "back_slat", "back_rail", "back_post"))
        assert back[:, 2].mean() > seat[:, 2].mean() + 0.05, "the back sits at +Z (front is -Z)"
        assert back[:, 1].max() > seat[:, 1].max() + 0.1, "the back rises above the seat"
        support = _verts(parts, ("leg_", "base_", "caster_", "runner_"))
        assert seat[:, 1].min() > support[:, 1].mean(), "seat above the legs"
        assert abs(support[:, 1].min() - _verts(parts, "")[:, 1].min()) < 1e-9, "legs reach the floor"


# ---------------------------------------------------------------- variation

def _spread(values) -> float:
    values = np.asarray(values)
    return float(values.max() / values.min())


def test_cars_vary():
    hl, wl, wheel_r, extras = [], [], [], set()
    for index in range(20):
        parts = _parts("cars", index, 2)
        ext = _extent(_verts(parts, ""))
        hl.append(ext[1] / ext[2])
        wl.append(ext[0] / ext[2])
        wheel_r.append(_extent(parts["wheel_0"].vertices)[1] / ext[2])
        extras |= {n.rsplit("_", 1)[0] for n in parts if n.startswith(("spoiler", "roof", "bed"))}
    assert _spread(hl) > 1.3 and _spread(wl) > 1.15 and _spread(wheel_r) > 1.2
    assert len(extras) >= 2, extras


def test_chairs_vary():
    hw, legs, backs, extras = [], set(), set(), set()
    for index in range(20):
        parts = _parts("chairs", index, 2)
        ext = _extent(_verts(parts, ""))
        hw.append(ext[1] / ext[0])
        legs.add(sum(n.startswith("leg_") for n in parts))
        backs.add("panel" if "back_panel" in parts else
                  "slats" if "back_slat_0" in parts else "rails")
        extras |= {n.split("_")[0] for n in parts if n.startswith(("arm_", "stretcher_", "seat_cushion", "runner_"))}
    assert _spread(hw) > 1.3
    assert legs == {0, 4} or len(legs) >= 2, legs
    assert len(backs) >= 2, backs
    assert len(extras) >= 2, extras


def test_airplanes_vary():
    zx, yx, engines = [], [], set()
    for index in range(20):
        parts = _parts("airplanes", index, 2)
        ext = _extent(_verts(parts, ""))
        zx.append(ext[2] / ext[0])
        yx.append(ext[1] / ext[0])
        engines.add(sum(n.startswith("engine_") for n in parts))
    assert _spread(zx) > 1.15 and _spread(yx) > 1.3
    assert len(engines) >= 2, engines


# ---------------------------------------------------------------- OBJ output

def test_write_obj_round_trip(tmp_path):
    for category in CATS:
        model = P.generate(category, 1, 9)
        path = P.write_obj(model, tmp_path / category)
        assert path == tmp_path / category / "model.obj"
        assert {p.name for p in path.parent.iterdir()} == {"model.obj", "model.mtl", "texture.png"}
        mtl = (path.parent / "model.mtl").read_text()
        assert "newmtl body" in mtl and "map_Kd texture.png" in mtl and "Kd 1.000000 1.000000 1.000000" in mtl
        text = path.read_text()
        assert "mtllib model.mtl" in text and "usemtl body" in text
        first_face = next(line for line in text.splitlines() if line.startswith("f "))
        assert re.fullmatch(r"f \d+/\d+ \d+/\d+ \d+/\d+", first_face)

        loaded = trimesh.load(path, force="mesh", process=False)
        assert len(loaded.faces) == len(model.faces)
        assert np.abs(loaded.vertices[loaded.faces] - model.vertices[model.faces]).max() < 1e-6
        assert isinstance(loaded.visual, trimesh.visual.texture.TextureVisuals)
        assert np.abs(loaded.visual.uv[loaded.faces] - model.uvs).max() < 1e-6
        image = loaded.visual.material.image
        assert image is not None and image.size == (model.texture.shape[1], model.texture.shape[0])
        assert np.array_equal(np.asarray(image.convert("RGB")), model.texture)

        again = P.write_obj(P.generate(category, 1, 9), tmp_path / (category + "_again"))
        for name in ("model.obj", "model.mtl", "texture.png"):
            assert (path.parent / name).read_bytes() == (again.parent / name).read_bytes(), name
