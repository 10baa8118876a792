"""Geometry checks: NOCS points reproject onto their pixels, views agree with each other,
the DLT recovers each camera, and the union of the views' points matches the mesh."""

from __future__ import annotations

import numpy as np

from ..geometry import cameras, dlt, projection
from .mesh import InstanceMesh, find_mesh, mesh_candidates, surface_distance  # noqa: F401 (find_mesh: API)
from .report import Tolerances, record_skip

DLT = "camera DLT"  # the skip's name in the summary line


def check_geometry(views: list[dict], rel, tol: Tolerances, problem, stats: dict) -> None:
    rng = np.random.default_rng(0)
    worst_rep, worst_depth, dlt_rms, centre_err, cross, dlt_skipped = 0.0, 0.0, [], [], [], []
    for v in views:
        mask = v["mask"]
        if not mask.any():
            problem(v["exr"], "geometry", "the object is not in the view (empty mask)")
            continue
        pixels = projection.pixel_grid(mask)
        for layer in (0, 1):
            points = projection.nocs_to_world(v["points"][layer], v["centre"], v["diag"])
            uv, z = projection.project(points, v["K"], v["w2c"])
            err = np.linalg.norm(uv - pixels, axis=1)
            derr = np.abs(z - v["depths"][layer]) / v["diag"]
            p99, mx, dp99 = np.percentile(err, 99), err.max(), np.percentile(derr, 99)
            worst_rep, worst_depth = max(worst_rep, p99), max(worst_depth, dp99)
            if p99 > tol.reprojection_px_p99 or mx > tol.reprojection_px_max:
                problem(v["exr"], "geometry", f"layer 0{layer} NOCS points do not project onto their pixels "
                        f"with the camera of {v['pose']} (p99 {p99:.3g} px, max {mx:.3g} px)")
            if dp99 > tol.depth_rel_p99:
                problem(v["exr"], "geometry", f"layer 0{layer} depth disagrees with the NOCS points seen by "
                        f"the camera of {v['pose']} (p99 {dp99:.3g} diagonals)")
        points = projection.nocs_to_world(v["points"][0], v["centre"], v["diag"])
        reason = dlt_degenerate(points, v["diag"], tol)
        if reason is None:
            pick = rng.choice(len(points), size=min(len(points), 4000), replace=False)
            try:
                with np.errstate(all="ignore"):
                    P = dlt.dlt(pixels[pick], points[pick])
                    rms = dlt.reprojection_rms(P, pixels[pick], points[pick])
                    _, _, _, c = dlt.decompose(P)
                if not (np.isfinite(rms) and np.isfinite(c).all()):
                    raise np.linalg.LinAlgError("no finite solution")
            except (np.linalg.LinAlgError, ValueError):
                reason = "no unique DLT solution in a view"
        if reason is not None:
            dlt_skipped.append(v["index"])
            record_skip(stats, DLT, reason)
            continue
        true_c = cameras.invert_rigid(v["w2c"])[:3, 3]
        dlt_rms.append(rms)
        centre_err.append(float(np.linalg.norm(c - true_c) / v["diag"]))
        if rms > tol.dlt_rms_px:
            problem(v["exr"], "geometry", f"DLT from the NOCS map does not recover the camera "
                    f"(reprojection RMS {rms:.3g} px)")
    for v in views:
        if not v["mask"].any():
            continue
        points = projection.nocs_to_world(v["points"][0], v["centre"], v["diag"])
        pick = rng.choice(len(points), size=min(len(points), 2000), replace=False)
        points = points[pick]
        footprint = v["depths"][0][pick] / v["K"][0, 0]  # pixel size at the point in view v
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
    if dlt_skipped:
        stats["dlt_skipped_views"] = dlt_skipped


def dlt_degenerate(points: np.ndarray, diagonal: float, tol: Tolerances) -> str | None:
    """Why the DLT cannot recover a camera from these (n, 3) first-hit points, or None.

    The DLT determines the 3x4 projection only from points that span 3D: with coplanar
    points its linear system has a 4-dimensional null space and the solver returns any
    member of it (reprojection RMS of 5e4 px, or a singular K). Points count as coplanar
    when the smallest singular value of the centred points (in diagonals) is below
    ``tol.dlt_planarity`` times the largest (docs/accuracy.md, "Verify tolerances").
    """
    if len(points) < tol.dlt_min_points:
        return f"fewer than {tol.dlt_min_points} points in a view"
    centred = (points - points.mean(axis=0)) / diagonal
    try:
        s = np.linalg.svd(centred, compute_uv=False)
    except np.linalg.LinAlgError:
        return "no unique DLT solution in a view"
    if not np.isfinite(s).all() or s[0] <= 0 or s[2] < tol.dlt_planarity * s[0]:
        return "nearly coplanar points in a view"
    return None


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
    H, W = other["mask"].shape
    uv, z = projection.project(points, other["K"], other["w2c"])
    u, v = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
    finer = z / other["K"][0, 0] <= footprint
    inside = (u >= 1) & (u < W - 1) & (v >= 1) & (v < H - 1) & (z > 0) & finer
    if inside.sum() < 20:
        return None
    if "near_far" not in other:  # once per view, whichever view's points it judges
        other["near_far"] = near_far(other["depth0"], other["mask"])
    near, far = other["near_far"]
    nearest = near[v[inside], u[inside]].astype(np.float64)
    farthest = far[v[inside], u[inside]].astype(np.float64)
    # judge where ``other`` sees the object on a smooth patch: near silhouettes, depth steps and
    # grazing surfaces a pixel's depth says little about a point a fraction of a pixel away
    seen = np.isfinite(nearest) & (farthest - nearest < tol.cross_view_smooth * other["diag"])
    if seen.sum() < 100:  # too few to judge a fraction (small or distant objects)
        return None
    front = z[inside][seen] < nearest[seen] - tol.cross_view_depth * other["diag"]
    return float(front.mean())


def near_far(depth: np.ndarray, mask: np.ndarray, size: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """The nearest and farthest first-hit depth in each pixel's ``size`` x ``size`` neighbourhood
    (+inf and -inf where it holds no object pixel): ``scipy.ndimage`` minimum and maximum filters
    of the masked depth, computed on the mask's bounding box grown by the filter's reach (the
    same values: farther out every neighbourhood is empty)."""
    from scipy import ndimage

    near = np.full(mask.shape, np.inf, dtype=depth.dtype)
    far = np.full(mask.shape, -np.inf, dtype=depth.dtype)
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    if rows.size:
        reach = size // 2
        r0, r1 = max(rows[0] - reach, 0), min(rows[-1] + reach + 1, mask.shape[0])
        c0, c1 = max(cols[0] - reach, 0), min(cols[-1] + reach + 1, mask.shape[1])
        # the bounding box plus two reaches: the filters' borders (mode "reflect") then see only
        # empty pixels, as they do in the whole image
        R0, R1 = max(r0 - reach, 0), min(r1 + reach, mask.shape[0])
        C0, C1 = max(c0 - reach, 0), min(c1 + reach, mask.shape[1])
        m, d = mask[R0:R1, C0:C1], depth[R0:R1, C0:C1]
        sub = (slice(r0 - R0, r1 - R0), slice(c0 - C0, c1 - C0))
        near[r0:r1, c0:c1] = ndimage.minimum_filter(np.where(m, d, np.inf), size=size)[sub]
        far[r0:r1, c0:c1] = ndimage.maximum_filter(np.where(m, d, -np.inf), size=size)[sub]
    return near, far


CHAMFER = "Chamfer to the mesh"  # the skip's name in the summary line


def check_against_mesh(out, record, views, rel, tol: Tolerances, problem, stats, mesh_root,
                       *, mesh: InstanceMesh | None = None) -> None:
    """The union of both layers over the views against the mesh surface.

    Judged: ``chamfer_to_mesh_x100``, the one-way Chamfer x100 from the union to the mesh
    surface (mean squared distance of the points to the surface, in diagonals, x100): maps
    that come from this mesh lie on it up to float precision, whatever the number of views
    and the image size. Reported, not judged: ``chamfer_x100``, the paper's two-way Chamfer
    against 8000 surface samples; its mesh-to-union half measures how much of the mesh the
    views saw, which few or small views leave large on clean data (docs/accuracy.md,
    "Verify tolerances"). Where the mesh is not found, both are None and the skip is
    recorded (``stats["skipped"]``) with where it was looked for."""
    import trimesh

    from ..geometry.chamfer import chamfer, prune

    mesh = mesh if mesh is not None else InstanceMesh(out, record, mesh_root)
    loaded = mesh.get()
    if mesh.path is not None:
        stats["mesh"] = str(mesh.path)
    if loaded is None and not mesh.load_error:
        stats["chamfer_x100"] = stats["chamfer_to_mesh_x100"] = None
        record_skip(stats, CHAMFER, mesh.reason)
        return
    union = np.concatenate([v["points"][layer] for v in views for layer in (0, 1)])
    if not len(union):
        stats["chamfer_x100"] = stats["chamfer_to_mesh_x100"] = None
        record_skip(stats, CHAMFER, "no object pixel in any view")
        return
    try:
        if loaded is None:
            raise ValueError(mesh.load_error)
        surface, _ = trimesh.sample.sample_surface(loaded, 8000, seed=0)
        centre, diag = views[0]["centre"], views[0]["diag"]
        points = prune(union, 8000, 0)
        truth = (np.asarray(surface) - centre) / diag + 0.5
        two_way = 100 * chamfer(points, truth)
        dist = surface_distance(loaded, projection.nocs_to_world(points, centre, diag)) / diag
    except Exception as exc:
        problem(str(mesh.path), "geometry", f"cannot sample the mesh ({type(exc).__name__}: {exc})")
        return
    one_way = float(100 * np.mean(dist ** 2))
    stats.update({"chamfer_x100": two_way, "chamfer_to_mesh_x100": one_way,
                  "mesh_distance_max_diagonals": float(dist.max())})
    if one_way > tol.chamfer_to_mesh_x100:
        problem(rel, "geometry", f"union of the views' points is far from the mesh surface "
                f"(one-way Chamfer x100 {one_way:.3g} > {tol.chamfer_to_mesh_x100}; "
                f"farthest point {dist.max():.3g} diagonals)")
