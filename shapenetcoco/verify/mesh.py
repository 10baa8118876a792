"""The mesh an instance was rendered from: where verify finds it, and what verify measures on it.

- :func:`find_mesh` / :func:`mesh_candidates`: the dataset's own ``sources/``, ``--meshes DIR``
  laid out the way generate reads meshes, then the recorded path (docs/accuracy.md,
  "Meshes for the Chamfer check");
- :class:`InstanceMesh`: loaded once per instance, on first use (the Chamfer check, and the
  background check of a view where the mask does not explain Color_00);
- :func:`edge_footprint`: the pixels whose RGB filter footprint a projected mesh edge touches,
  i.e. where geometry too thin for the mask's pixel-centre sampling can still show in Color_00;
- :func:`surface_distance`: each point's distance to the mesh surface.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np

from ..dataset import contract
from ..geometry import projection
from ..meshes.prepare import SHAPENET_FRAME, MeshError, read_geometry

# The shaded RGB render's pixel filter (blender_scripts/scene_setup.py, set_shading_quality:
# ``pixel_filter_type = "BLACKMAN_HARRIS"``, ``filter_width = 1.5``; EEVEE's default film filter
# is 1.5 px too). Cycles draws each sample's offset from the pixel centre within +-width/2 on
# each axis, so geometry reaches a pixel of Color_00 when it comes within this distance
# (Chebyshev, pixels) of the pixel centre. The mask samples the pixel centre only.
RGB_FILTER_WIDTH_PX = 1.5
RGB_FILTER_RADIUS_PX = RGB_FILTER_WIDTH_PX / 2
EDGE_STEP_PX = 0.5  # projected edges are sampled at least this densely (Chebyshev, pixels)


def _regular_file(path: Path) -> bool:
    """A regular file (a symlink to one counts: the callers check where it resolves to)."""
    try:
        return stat.S_ISREG(os.stat(path).st_mode)
    except (OSError, ValueError):
        return False


def find_mesh(out: Path, record: dict, mesh_root: str | Path | None) -> tuple[Path | None, str]:
    """The mesh an instance was rendered from, or None and why it was not found.

    Meshes the dataset carries (procedural) lie in ``OUT/sources/<key>/``. An input mesh is
    looked up below ``mesh_root`` (``--meshes``, see :func:`mesh_candidates`), then at the
    recorded path; without ``mesh_root``, at the recorded path only. Only regular files are
    taken (never a device or a FIFO named by the manifest).
    """
    source = record.get("source")
    if isinstance(source, dict) and "path" in source:  # ShapeNet: {"kind", "path", "root", "version"}
        source = source["path"]
    if isinstance(source, dict):
        try:
            path = contract.inside(out, f"{contract.source_rel(contract.record_key(record))}/model.obj")
        except contract.UnsafePath:
            return None, "the mesh the dataset carries is not inside OUT"
        return (path, "") if _regular_file(path) else (None, "the mesh the dataset carries is missing")
    if not isinstance(source, str) or not source or "\x00" in source:
        return None, "no source mesh recorded"
    recorded = Path(source)
    if mesh_root is not None:
        found = next(mesh_candidates(Path(mesh_root), record, recorded), None)
        if found is not None:
            return found, ""
    if _regular_file(recorded):
        return recorded, ""
    return None, f"mesh not found in {mesh_root}" if mesh_root is not None else "mesh not found: pass --meshes DIR"


def mesh_candidates(mesh_root: Path, record: dict, recorded: Path):
    """Mesh files below ``mesh_root`` for an instance, laid out the way generate reads them, in order:
    ``<synset>/<model_id>/model.obj``, ``<synset>/<model_id>/models/model_normalized.obj``
    (ShapeNet v1/v2), ``<model_id>/model.obj``, the mesh file in ``<model_id>/`` (the one with
    the recorded file name, else the only one), ``<model_id>.<ext>``, then the recorded path's
    trailing parts below ``mesh_root`` (longest first; the file name alone last). Only files
    that resolve inside ``mesh_root`` are given (no ``..``, no symlink out of it)."""
    from ..sources.meshfolder import MESH_SUFFIXES

    root = mesh_root.resolve()

    def inside(*parts: str) -> Path | None:
        try:
            path = root.joinpath(*parts).resolve()
            return path if path.is_relative_to(root) and _regular_file(path) else None
        except (OSError, RuntimeError, ValueError):
            return None

    synset, model_id = str(record.get("synset") or ""), str(record.get("model_id") or "")
    tries: list = []
    if synset and model_id:
        tries += [(synset, model_id, "model.obj"), (synset, model_id, "models", "model_normalized.obj")]
    if model_id:
        tries += [(model_id, "model.obj"), (model_id, recorded.name)]
    for parts in tries:
        if (found := inside(*parts)) is not None:
            yield found
    if model_id:
        try:
            d = (root / model_id).resolve()
            names = sorted(p.name for p in d.iterdir()) if d.is_relative_to(root) and d.is_dir() else []
        except (OSError, ValueError):
            names = []
        meshes = [p for p in (inside(model_id, n) for n in names if Path(n).suffix.lower() in MESH_SUFFIXES)
                  if p is not None]
        if len(meshes) == 1:
            yield meshes[0]
        for suffix in sorted(MESH_SUFFIXES, key=lambda x: (x != recorded.suffix.lower(), x)):
            if (found := inside(model_id + suffix)) is not None:
                yield found
    tail = [p for p in recorded.parts if p != recorded.anchor]
    for n in range(len(tail), 0, -1):
        if (found := inside(*tail[-n:])) is not None:
            yield found


def source_axes(record: dict) -> tuple[str, str]:
    """(up, front) of the source mesh's file as ``--up``/``--front`` recorded them (ShapeNet's
    frame when the source records none)."""
    source = record.get("source")
    if not isinstance(source, dict):
        return SHAPENET_FRAME
    return (str(source.get("up", SHAPENET_FRAME[0])), str(source.get("front", SHAPENET_FRAME[1])))


class InstanceMesh:
    """An instance's mesh, found and loaded on first use, then kept for its other checks; read
    by generate's reader (``meshes.prepare.read_geometry``: the same parser, checks and
    triangles as rendered), a ``--meshes``/``--bop`` source with other axes rotated into
    ShapeNet's frame, as it was rendered.

    ``get()`` returns the ``trimesh.Trimesh`` or None; ``path`` is the file used,
    ``reason`` why there is none (not found, or it does not load).
    """

    def __init__(self, out: Path, record: dict, mesh_root: str | Path | None):
        self.out, self.record, self.mesh_root = Path(out), record, mesh_root
        self.path: Path | None = None
        self.reason = ""
        self.load_error = ""  # the mesh was found but does not load: a problem, not a skip
        self._mesh = None
        self._edges = None
        self._tried = False

    def get(self):
        if not self._tried:
            self._tried = True
            self.path, self.reason = find_mesh(self.out, self.record, self.mesh_root)
            if self.path is not None:
                import trimesh

                try:  # generate's own reader: the same parse, checks and triangles as rendered
                    vertices, triangles = read_geometry(self.path, source_axes(self.record), self.asset_root())
                    self._mesh = trimesh.Trimesh(vertices, triangles, process=False)
                except MeshError as exc:
                    self.load_error = str(exc)
                    self.reason = f"the mesh does not load ({self.load_error})"
        return self._mesh

    def asset_root(self) -> Path:
        """The folder that bounds the files the mesh names, as generate bounded them: ``--meshes``
        of verify, else the recorded source root, when the mesh lies inside; else its folder."""
        source = self.record.get("source")
        recorded = source.get("root") if isinstance(source, dict) else None
        mesh = self.path.resolve()
        for root in (self.mesh_root, recorded):
            if isinstance(root, (str, Path)) and str(root):
                try:
                    if Path(root).is_dir() and mesh.is_relative_to(Path(root).resolve()):
                        return Path(root)
                except OSError:
                    continue
        return self.path.parent

    def edges(self) -> np.ndarray:
        """(m, 2) vertex indices of the mesh's distinct edges."""
        if self._edges is None:
            faces = np.asarray(self.get().faces, dtype=np.int64)
            pairs = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
            self._edges = np.unique(np.sort(pairs, axis=1), axis=0)
        return self._edges


def edge_footprint(vertices: np.ndarray, edges: np.ndarray, K: np.ndarray, w2c: np.ndarray,
                   shape: tuple[int, int], *, chunk: int = 200_000) -> np.ndarray:
    """(H, W) bool: pixels whose RGB filter footprint a projected mesh edge may touch.

    Geometry that reaches a pixel's footprint without covering its centre has an edge
    inside the footprint (a triangle meeting the footprint but not the centre has part of
    its boundary there). Each edge is sampled every :data:`EDGE_STEP_PX` pixels, so every
    point of it lies within ``EDGE_STEP_PX / 2`` of a sample; a pixel is marked when its
    centre may lie within :data:`RGB_FILTER_RADIUS_PX` of the edge: within
    ``floor(radius + step / 2 + 0.5)`` pixels (Chebyshev) of a sample's nearest pixel.
    Conservative: it marks every such pixel and a few more. Edges with an end behind the
    camera are left out (the sampled cameras keep the whole object in front of them).
    """
    from scipy import ndimage

    H, W = shape
    reach = int(np.floor(RGB_FILTER_RADIUS_PX + EDGE_STEP_PX / 2 + 0.5))
    marks = np.zeros((H + 2 * reach, W + 2 * reach), dtype=bool)
    uv, z = projection.project(np.asarray(vertices, dtype=np.float64), np.asarray(K, dtype=np.float64), w2c)
    front = (z > 0) & np.isfinite(uv).all(axis=1)
    edges = edges[front[edges[:, 0]] & front[edges[:, 1]]]
    lo, hi = np.array([-reach - 1.0, -reach - 1.0]), np.array([W + reach, H + reach], dtype=np.float64)
    for s in range(0, len(edges), chunk):
        e = edges[s:s + chunk]
        a, b = uv[e[:, 0]], uv[e[:, 1]]
        # an edge wholly beyond one side of the image (and its reach) marks nothing
        keep = ~((np.maximum(a, b) < lo) | (np.minimum(a, b) > hi)).any(axis=1)
        a, b = a[keep], b[keep]
        if not len(a):
            continue
        n = np.minimum(np.ceil(np.abs(b - a).max(axis=1) / EDGE_STEP_PX), 4 * (H + W)).astype(np.int64) + 1
        which = np.repeat(np.arange(len(a)), n)
        t = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(np.maximum(n - 1, 1), n)
        p = a[which] + (b[which] - a[which]) * t[:, None]
        c, r = np.rint(p[:, 0]).astype(np.int64) + reach, np.rint(p[:, 1]).astype(np.int64) + reach
        ok = (c >= 0) & (c < W + 2 * reach) & (r >= 0) & (r < H + 2 * reach)
        marks[r[ok], c[ok]] = True
    if reach:
        marks = ndimage.binary_dilation(marks, structure=np.ones((2 * reach + 1, 2 * reach + 1), dtype=bool))
    return marks[reach:reach + H, reach:reach + W]


def surface_distance(mesh, points: np.ndarray, samples: int = 100_000, k: int = 8) -> np.ndarray:
    """(n,) distance of each point (model units) to the mesh surface, from above: the exact
    closest point on the triangles of the point's ``k`` nearest surface samples (``samples``
    drawn by area, plus every face's centroid so that no small face goes unsampled). Pure
    numpy and a KD-tree; no spatial index package needed."""
    import trimesh
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=np.float64)
    vertices, faces = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)
    surface, face = trimesh.sample.sample_surface(mesh, samples, seed=0)
    surface = np.concatenate([np.asarray(surface, dtype=np.float64), vertices[faces].mean(axis=1)])
    face = np.concatenate([np.asarray(face, dtype=np.int64), np.arange(len(faces))])
    k = min(k, len(surface))
    _, index = cKDTree(surface).query(points, k=k)
    # each point's candidate faces, once each (its nearest samples often lie on one face)
    near = np.sort(face[np.asarray(index).reshape(len(points), k)], axis=1)
    first = np.ones(near.shape, dtype=bool)
    first[:, 1:] = near[:, 1:] != near[:, :-1]
    which = np.repeat(np.arange(len(points)), k)[first.ravel()]
    repeated = points[which]
    closest = trimesh.triangles.closest_point(vertices[faces[near[first]]], repeated)
    dist = np.linalg.norm(closest - repeated, axis=1)
    dist = np.where(np.isfinite(dist), dist, np.inf)
    return np.minimum.reduceat(dist, np.flatnonzero(np.r_[True, which[1:] != which[:-1]]))
