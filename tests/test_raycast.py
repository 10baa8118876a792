"""Tests of the independent ray-cast reference (tests/raycast.py)."""

from __future__ import annotations

import time

import numpy as np
import pytest
import trimesh

try:  # tests/ on sys.path (pytest rootdir-relative import, no tests/__init__.py)
    from raycast import cast_layers, pixel_rays, sorted_hits
except ImportError:  # pragma: no cover - tests/ is a package
    from tests.raycast import cast_layers, pixel_rays, sorted_hits

W, H = 64, 48
F = 52.5  # front face of the unit cube at depth 2.5 spans 2 * 0.5 / 2.5 * F = 21 px
CX, CY = 32.0, 24.0  # pixel (v=24, u=32) looks exactly down the optical axis
K = np.array([[F, 0.0, CX], [0.0, F, CY], [0.0, 0.0, 1.0]])
EYE = np.array([0.0, 0.0, 3.0])
DIAG = np.sqrt(3.0)


def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """OpenCV world_to_camera: z toward target, y down, x = y cross z (right)."""
    eye = np.asarray(eye, float)
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, float)
    y = -(up - up.dot(z) * z)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    M = np.eye(4)
    M[:3, :3] = np.stack([x, y, z])
    M[:3, 3] = -M[:3, :3] @ eye
    return M


W2C = look_at(EYE, (0.0, 0.0, 0.0))


def cube(centre=(0.0, 0.0, 0.0)):
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    return np.asarray(box.vertices) + np.asarray(centre), np.asarray(box.faces)


def cast(vertices, faces, k=K, w2c=W2C, width=W, height=H, centre=(0.0, 0.0, 0.0), diag=DIAG):
    return cast_layers(vertices, faces, k, w2c, width, height, np.asarray(centre), diag)


def front_point(v, u, z_plane):
    """World point where the ray of pixel (v, u) meets the plane z = z_plane."""
    s = EYE[2] - z_plane  # camera depth of that plane
    return np.array([(u - CX) / F * s, -(v - CY) / F * s, z_plane])


# pixel off both face diagonals, well inside the front face
PV, PU = 25, 35


def test_look_at_convention():
    R = W2C[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1.0)
    # world +X is camera right, world +Y (up) is camera -y, camera looks along -Z
    np.testing.assert_allclose(R, np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    np.testing.assert_allclose(W2C[:3, :3] @ EYE + W2C[:3, 3], 0.0, atol=1e-12)


def test_pixel_rays_shapes_and_order():
    o, d = pixel_rays(K, W2C, W, H)
    assert o.shape == d.shape == (H * W, 3)
    np.testing.assert_allclose(o, np.broadcast_to(EYE, o.shape))
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    # optical axis pixel
    np.testing.assert_allclose(d[24 * W + 32], [0.0, 0.0, -1.0], atol=1e-15)
    # row-major: index v * W + u; u grows to world +X, v grows to world -Y
    for v, u in [(0, 0), (5, 7), (47, 63), (PV, PU)]:
        expect = np.array([(u - CX) / F, -(v - CY) / F, -1.0])
        np.testing.assert_allclose(d[v * W + u], expect / np.linalg.norm(expect), atol=1e-14)


def test_cube_centre_pixel():
    out = cast(*cube())
    v, u = 24, 32
    # the optical axis runs through the face diagonals (shared edges) of the
    # front and back faces: each is reported by both triangles
    assert out["hits_dedup"][v, u] == 2
    assert out["hits"][v, u] in (2, 3, 4)
    assert out["mask_00"][v, u] and out["mask_01"][v, u]
    assert out["depth_00"][v, u] == pytest.approx(2.5, abs=1e-12)
    assert out["depth_01"][v, u] == pytest.approx(3.5, abs=1e-12)
    np.testing.assert_allclose(out["points_00"][v, u], [0.0, 0.0, 0.5], atol=1e-12)
    np.testing.assert_allclose(out["points_01"][v, u], [0.0, 0.0, -0.5], atol=1e-12)
    np.testing.assert_allclose(out["nocs_00"][v, u], [0.5, 0.5, 0.5 / DIAG + 0.5], atol=1e-12)
    np.testing.assert_allclose(out["nocs_01"][v, u], [0.5, 0.5, -0.5 / DIAG + 0.5], atol=1e-12)


def test_cube_off_axis_pixel_analytic():
    out = cast(*cube())
    assert out["hits"][PV, PU] == 2
    assert out["hits_dedup"][PV, PU] == 2
    p0 = front_point(PV, PU, 0.5)
    p1 = front_point(PV, PU, -0.5)
    np.testing.assert_allclose(out["points_00"][PV, PU], p0, atol=1e-12)
    np.testing.assert_allclose(out["points_01"][PV, PU], p1, atol=1e-12)
    assert out["depth_00"][PV, PU] == pytest.approx(2.5, abs=1e-12)
    assert out["depth_01"][PV, PU] == pytest.approx(3.5, abs=1e-12)
    np.testing.assert_allclose(out["nocs_00"][PV, PU], p0 / DIAG + 0.5, atol=1e-12)
    # NOCS with a non-trivial centre / diagonal
    c = np.array([0.1, -0.2, 0.3])
    out2 = cast(*cube(), centre=c, diag=2.0)
    np.testing.assert_allclose(out2["nocs_01"][PV, PU], (p1 - c) / 2.0 + 0.5, atol=1e-12)


def test_cube_footprint_matches_pinhole_projection():
    out = cast(*cube())
    assert out["hits"].dtype == np.int32 and out["hits_dedup"].dtype == np.int32
    assert out["mask_00"].dtype == bool
    assert out["depth_00"].dtype == np.float64 and out["nocs_00"].shape == (H, W, 3)
    # front face x, y in [-0.5, 0.5] at depth 2.5 -> |u - CX| <= F * 0.5 / 2.5 = 10.5
    half = F * 0.5 / 2.5
    vv, uu = np.mgrid[0:H, 0:W]
    expect = (np.abs(uu - CX) < half) & (np.abs(vv - CY) < half)
    np.testing.assert_array_equal(out["mask_00"], expect)
    np.testing.assert_array_equal(out["mask_01"], expect)
    cols = np.flatnonzero(out["mask_00"].any(axis=0))
    rows = np.flatnonzero(out["mask_00"].any(axis=1))
    assert cols.size == rows.size == 21  # ~ F * 1 / 2.5
    assert (cols[0], cols[-1], rows[0], rows[-1]) == (22, 42, 14, 34)
    # outside: no hits, everything zero
    outside = ~expect
    assert (out["hits"][outside] == 0).all() and (out["hits_dedup"][outside] == 0).all()
    for key in ("depth_00", "depth_01", "nocs_00", "nocs_01", "points_00", "points_01"):
        assert (out[key][outside] == 0).all(), key
    # inside: the whole front face is at depth 2.5; rays leave through the back
    # face (depth 3.5) or, near the rim, through a side face |x| = 0.5 or |y| = 0.5
    np.testing.assert_allclose(out["depth_00"][expect], 2.5, atol=1e-12)
    a = np.abs(uu - CX) / F
    b = np.abs(vv - CY) / F
    with np.errstate(divide="ignore"):
        exit_depth = np.minimum(3.5, np.minimum(0.5 / a, 0.5 / b))
    np.testing.assert_allclose(out["depth_01"][expect], exit_depth[expect], atol=1e-12)
    back = (np.abs(uu - CX) < F * 0.5 / 3.5) & (np.abs(vv - CY) < F * 0.5 / 3.5)
    assert back.sum() == 15 * 15
    np.testing.assert_allclose(out["depth_01"][back], 3.5, atol=1e-12)
    assert (out["depth_01"][expect & ~back] < 3.5).all()
    assert (out["hits_dedup"][expect] == 2).all()
    assert (out["hits"][expect] >= 2).all()


def test_face_order_does_not_matter():
    verts, faces = cube()
    rng = np.random.default_rng(0)
    perm = rng.permutation(len(faces))
    # also roll the vertex order of each face (flips nothing, keeps winding)
    shuffled = np.roll(faces[perm], 1, axis=1)
    a = cast(verts, faces)
    b = cast(verts, shuffled)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_two_overlapping_cubes_four_hits():
    v1, f1 = cube()
    v2, f2 = cube((0.0, 0.0, -0.5))  # interpenetrating, all four faces distinct
    verts = np.vstack([v1, v2])
    faces = np.vstack([f1, f2 + len(v1)])
    out = cast(verts, faces)
    assert out["hits"][PV, PU] == 4
    assert out["hits_dedup"][PV, PU] == 4
    assert out["depth_00"][PV, PU] == pytest.approx(2.5, abs=1e-12)
    assert out["depth_01"][PV, PU] == pytest.approx(4.0, abs=1e-12)
    np.testing.assert_allclose(out["points_01"][PV, PU], front_point(PV, PU, -1.0), atol=1e-12)
    # the middle hits exist, sorted along the ray
    o, d = pixel_rays(K, W2C, W, H)
    i = PV * W + PU
    h = sorted_hits(verts, faces, o[i : i + 1], d[i : i + 1])
    depths = h["points"] @ W2C[2, :3] + W2C[2, 3]
    np.testing.assert_allclose(depths, [2.5, 3.0, 3.5, 4.0], atol=1e-12)


def test_two_touching_cubes_duplicated_face():
    v1, f1 = cube()
    v2, f2 = cube((0.0, 0.0, -1.0))  # stacked: the face z = -0.5 exists twice
    verts = np.vstack([v1, v2])
    faces = np.vstack([f1, f2 + len(v1)])
    out = cast(verts, faces)
    assert out["hits"][PV, PU] == 4  # raw: the duplicated face counts twice
    assert out["hits_dedup"][PV, PU] == 3
    assert out["depth_00"][PV, PU] == pytest.approx(2.5, abs=1e-12)
    assert out["depth_01"][PV, PU] == pytest.approx(4.5, abs=1e-12)
    np.testing.assert_allclose(
        out["nocs_01"][PV, PU], front_point(PV, PU, -1.5) / DIAG + 0.5, atol=1e-12
    )


def _tiny_triangle_at_pixel(u, v, depth=2.0, size=0.02):
    """Triangle (in world coords) around the camera-frame point of pixel (u, v) at depth.

    ``size`` is in pixels, so it is far smaller than one pixel pitch.
    """
    centre_cam = np.array([(u - CX) / F, (v - CY) / F, 1.0]) * depth
    s = size * depth / F
    tri_cam = centre_cam + np.array([[-s, -s, 0.0], [s, -s, 0.0], [0.0, s, 0.0]])
    R, t = W2C[:3, :3], W2C[:3, 3]
    tri_world = (tri_cam - t) @ R  # R^T (x - t)
    return tri_world, np.array([[0, 1, 2]])


def test_pixel_centre_convention_tiny_triangle():
    verts, faces = _tiny_triangle_at_pixel(7, 5)
    out = cast(verts, faces)
    expect = np.zeros((H, W), bool)
    expect[5, 7] = True
    np.testing.assert_array_equal(out["mask_00"], expect)
    assert out["hits"][5, 7] == 1 and out["hits"].sum() == 1
    assert out["depth_00"][5, 7] == pytest.approx(2.0, abs=1e-12)
    assert out["depth_01"][5, 7] == pytest.approx(2.0, abs=1e-12)
    # the same triangle shifted by half a pixel in u, v or both hits nothing
    for du, dv in [(0.5, 0.0), (0.0, 0.5), (-0.5, -0.5), (0.5, 0.5)]:
        verts, faces = _tiny_triangle_at_pixel(7 + du, 5 + dv)
        assert cast(verts, faces)["hits"].sum() == 0, (du, dv)


def test_nothing_visible():
    verts, faces = cube()
    away = look_at(EYE, (0.0, 0.0, 10.0))  # looking away from the cube
    out = cast(verts, faces, w2c=away)
    assert out["hits"].sum() == 0
    assert not out["mask_00"].any()
    assert (out["depth_00"] == 0).all() and (out["nocs_01"] == 0).all()
    out = cast(np.zeros((0, 3)), np.zeros((0, 3), int))
    assert out["hits"].shape == (H, W) and out["hits"].sum() == 0


def test_sphere_against_analytic_and_speed():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)  # 5120 faces
    # two copies with slightly different radii -> ~10k triangles, 4 layers
    inner = trimesh.creation.icosphere(subdivisions=4, radius=0.6)
    verts = np.vstack([sphere.vertices, inner.vertices])
    faces = np.vstack([sphere.faces, inner.faces + len(sphere.vertices)])
    assert len(faces) == 10240
    eye = np.array([0.4, 0.8, 2.6])
    w2c = look_at(eye, (0.0, 0.0, 0.0))
    k = np.array([[40.0, 0.0, 31.5], [0.0, 40.0, 23.5], [0.0, 0.0, 1.0]])

    t0 = time.perf_counter()
    out = cast_layers(verts, faces, k, w2c, W, H, np.zeros(3), 2.0 * np.sqrt(3.0))
    elapsed = time.perf_counter() - t0
    assert elapsed < 30.0, elapsed  # a few seconds in practice

    o, d = pixel_rays(k, w2c, W, H)
    # analytic ray / unit sphere: |o + s d|^2 = 1
    b = np.einsum("ij,ij->i", o, d)
    c = np.einsum("ij,ij->i", o, o) - 1.0
    disc = b * b - c
    inside = (disc > 0).reshape(H, W)
    s_near = (-b - np.sqrt(np.maximum(disc, 0))).reshape(H, W)
    s_far = (-b + np.sqrt(np.maximum(disc, 0))).reshape(H, W)
    # pixels comfortably inside / outside the silhouette agree exactly
    margin = (disc > 0.05).reshape(H, W)
    outside = (disc < -0.05).reshape(H, W)
    assert margin.sum() > 500
    assert out["mask_00"][margin].all()
    assert not out["mask_00"][outside].any()
    assert (out["hits_dedup"][margin] >= 2).all()
    # the tessellated sphere lies inside the true one by at most the sagitta
    dist0 = np.linalg.norm(out["points_00"] - eye, axis=-1)
    dist1 = np.linalg.norm(out["points_01"] - eye, axis=-1)
    np.testing.assert_allclose(dist0[margin], s_near[margin], atol=5e-3)
    np.testing.assert_allclose(dist1[margin], s_far[margin], atol=5e-3)
    assert (dist0[margin] >= s_near[margin] - 1e-9).all()
    assert (dist1[margin] <= s_far[margin] + 1e-9).all()
    # depth is camera-frame z of the hit point
    z0 = out["points_00"] @ w2c[2, :3] + w2c[2, 3]
    np.testing.assert_allclose(out["depth_00"][inside & out["mask_00"]], z0[inside & out["mask_00"]])
    # rays through the inner sphere see 4 layers
    d_in = b * b - (np.einsum("ij,ij->i", o, o) - 0.36)
    through_inner = (d_in > 0.05).reshape(H, W)
    assert through_inner.sum() > 100
    assert (out["hits_dedup"][through_inner] >= 4).all()
