"""Geometry checks: NOCS points reproject onto their pixels, views agree with each other,
the DLT recovers each camera, and the union of the views' points matches the mesh."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import cameras, contract, dlt, geometry
from .report import Tolerances, record_skip


def check_geometry(views: list[dict], rel, tol: Tolerances, problem, stats: dict) -> None:
    rng = np.random.default_rng(0)
    worst_rep, worst_depth, dlt_rms, centre_err, cross = 0.0, 0.0, [], [], []
    for v in views:
        mask = v["mask"]
        if not mask.any():
            problem(v["exr"], "geometry", "the object is not in the view (empty mask)")
            continue
        pixels = geometry.pixel_grid(mask)
        for layer in (0, 1):
            points = geometry.nocs_to_world(v["nocs"][layer][mask], v["centre"], v["diag"])
            uv, z = geometry.project(points, v["K"], v["w2c"])
            err = np.linalg.norm(uv - pixels, axis=1)
            derr = np.abs(z - v["depth"][layer][mask]) / v["diag"]
            p99, mx, dp99 = np.percentile(err, 99), err.max(), np.percentile(derr, 99)
            worst_rep, worst_depth = max(worst_rep, p99), max(worst_depth, dp99)
            if p99 > tol.reprojection_px_p99 or mx > tol.reprojection_px_max:
                problem(v["exr"], "geometry", f"layer 0{layer} NOCS points do not project onto their pixels "
                        f"with the camera of {v['pose']} (p99 {p99:.3g} px, max {mx:.3g} px)")
            if dp99 > tol.depth_rel_p99:
                problem(v["exr"], "geometry", f"layer 0{layer} depth disagrees with the NOCS points seen by "
                        f"the camera of {v['pose']} (p99 {dp99:.3g} diagonals)")
        points = geometry.nocs_to_world(v["nocs"][0][mask], v["centre"], v["diag"])
        if len(points) >= 12:
            pick = rng.choice(len(points), size=min(len(points), 4000), replace=False)
            P = dlt.dlt(pixels[pick], points[pick])
            rms = dlt.reprojection_rms(P, pixels[pick], points[pick])
            _, _, _, c = dlt.decompose(P)
            true_c = cameras.invert_rigid(v["w2c"])[:3, 3]
            dlt_rms.append(rms)
            centre_err.append(float(np.linalg.norm(c - true_c) / v["diag"]))
            if rms > tol.dlt_rms_px:
                problem(v["exr"], "geometry", f"DLT from the NOCS map does not recover the camera "
                        f"(reprojection RMS {rms:.3g} px)")
    for v in views:
        if not v["mask"].any():
            continue
        points = geometry.nocs_to_world(v["nocs"][0][v["mask"]], v["centre"], v["diag"])
        pick = rng.choice(len(points), size=min(len(points), 2000), replace=False)
        points = points[pick]
        footprint = v["depth"][0][v["mask"]][pick] / v["K"][0, 0]  # pixel size at the point in view v
        for other in views:
            if other is v or not other["mask"].any():
                continue
            frac = cross_view_disagreement(points, footprint, other, tol)
            if frac is not None:
                cross.append(frac)
                if frac > tol.cross_view_fraction:
                    problem(v["exr"], "geometry", f"{100 * frac:.1f} % of its points that view "
                            f"{other['index']} should see disagree with view {other['index']}'s depth")
    stats.update({"reprojection_px_p99": worst_rep, "depth_rel_p99": worst_depth,
                  "dlt_rms_px_max": max(dlt_rms, default=None),
                  "dlt_centre_error_diagonals_max": max(centre_err, default=None),
                  "cross_view_disagreement_max": max(cross, default=None)})


def cross_view_disagreement(points: np.ndarray, footprint: np.ndarray, other: dict,
                            tol: Tolerances) -> float | None:
    """Fraction of ``points`` (world, (n, 3)) in front of what ``other`` sees where it should see them.

    Only points that ``other`` samples at least as finely as the view they come
    from are judged (``footprint``: (n,) pixel size at each point in its own
    view, in world units): a thin part a few pixels wide in a near view can fall
    between the pixel-centre rays of a far one.

    A point projecting into ``other``'s image is visible there unless something
    lies in front of it; it disagrees when it lies in front of every first-hit
    depth in its 5x5 neighbourhood by more than ``cross_view_depth`` diagonals
    (``other`` should have seen it). Only points landing where ``other`` sees the
    object on a smooth 5x5 patch are judged: a thin part can fall between
    pixel-centre rays, and a grazing surface changes depth fast across a pixel.
    """
    from scipy import ndimage

    H, W = other["mask"].shape
    uv, z = geometry.project(points, other["K"], other["w2c"])
    u, v = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
    finer = z / other["K"][0, 0] <= footprint
    inside = (u >= 1) & (u < W - 1) & (v >= 1) & (v < H - 1) & (z > 0) & finer
    if inside.sum() < 20:
        return None
    depth = other["depth"][0]
    nearest = ndimage.minimum_filter(np.where(other["mask"], depth, np.inf), size=5)[v[inside], u[inside]]
    farthest = ndimage.maximum_filter(np.where(other["mask"], depth, -np.inf), size=5)[v[inside], u[inside]]
    # judge where ``other`` sees the object on a smooth patch: near silhouettes, depth steps and
    # grazing surfaces a pixel's depth says little about a point a fraction of a pixel away
    seen = np.isfinite(nearest) & (farthest - nearest < tol.cross_view_smooth * other["diag"])
    if seen.sum() < 100:  # too few to judge a fraction (small or distant objects)
        return None
    front = z[inside][seen] < nearest[seen] - tol.cross_view_depth * other["diag"]
    return float(front.mean())


CHAMFER = "Chamfer to the mesh"  # the skip's name in the summary line


def find_mesh(out: Path, record: dict, mesh_root: str | Path | None) -> tuple[Path | None, str]:
    """The mesh an instance was rendered from, or None and why it was not found.

    Meshes the dataset carries (procedural) lie in ``OUT/sources/<key>/``. An input mesh is
    looked up below ``mesh_root`` (``--meshes``, see :func:`mesh_candidates`), then at the
    recorded path; without ``mesh_root``, at the recorded path only.
    """
    source = record.get("source")
    if isinstance(source, dict) and "path" in source:  # ShapeNet: {"kind", "path", "root", "version"}
        source = source["path"]
    if isinstance(source, dict):
        path = out / contract.source_rel(contract.record_key(record)) / "model.obj"
        return (path, "") if path.is_file() else (None, "the mesh the dataset carries is missing")
    if not isinstance(source, str) or not source:
        return None, "no source mesh recorded"
    recorded = Path(source)
    if mesh_root is not None:
        found = next(mesh_candidates(Path(mesh_root), record, recorded), None)
        if found is not None:
            return found, ""
    if recorded.is_file():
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
            return path if path.is_relative_to(root) and path.is_file() else None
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
        except OSError:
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


def check_against_mesh(out, record, views, rel, tol: Tolerances, problem, stats, mesh_root) -> None:
    """Chamfer x100 between the union of both layers over the views and the mesh surface.

    Where the mesh is not found, ``chamfer_x100`` is None and the skip is recorded
    (``stats["skipped"]``) with where it was looked for."""
    import trimesh

    from ..chamfer import chamfer, prune

    mesh_path, reason = find_mesh(Path(out), record, mesh_root)
    if mesh_path is None:
        stats["chamfer_x100"] = None
        record_skip(stats, CHAMFER, reason)
        return
    stats["mesh"] = str(mesh_path)
    try:
        mesh = trimesh.load(str(mesh_path), force="mesh", process=False, skip_materials=True)
        surface, _ = trimesh.sample.sample_surface(mesh, 8000, seed=0)
    except Exception as exc:
        problem(str(mesh_path), "geometry", f"cannot sample the mesh ({type(exc).__name__}: {exc})")
        return
    union = np.concatenate([v["nocs"][layer][v["mask"]] for v in views for layer in (0, 1)])
    centre, diag = views[0]["centre"], views[0]["diag"]
    truth = (np.asarray(surface) - centre) / diag + 0.5
    d = 100 * chamfer(prune(union, 8000, 0), truth)
    stats["chamfer_x100"] = d
    if d > tol.chamfer_x100:
        problem(rel, "geometry", f"union of the views' points is far from the mesh surface "
                f"(Chamfer x100 {d:.3g} > {tol.chamfer_x100})")
