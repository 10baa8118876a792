"""Pinhole views of equirectangular panoramas (pure numpy, never imports bpy).

Panorama frame and Blender's equirectangular convention
-------------------------------------------------------
Directions ``d = (x, y, z)`` are in the *panorama frame*, ``z`` up.  The
panorama image (``H`` rows x ``W`` columns, row 0 at the top) holds the
radiance seen in direction ``d`` at (pixel-edge coordinates, measured in
Blender 5.0's Environment Texture, so Blender lights an object with the same
panorama the same way)::

    col = (0.5 - atan2(y, x) / (2 pi)) * W        (wrapping modulo W)
    row = (0.5 - asin(z / |d|) / pi) * H          (from the top)

so ``+X`` is the centre column ``W / 2``, ``+Y`` is column ``W / 4`` (left of
centre), ``-Y`` column ``3 W / 4``, the zenith the top row.  Seen from
inside, the image is not mirrored: turning left (towards ``+Y``) moves to
smaller columns.  Pixel ``(row i, col j)`` is centred at edge coordinates
``(i + 1/2, j + 1/2)``.

Camera
------
OpenCV pinhole: camera axes ``x`` right, ``y`` down, ``z`` forward; pixel
centres at integer coordinates; output pixel ``(u, v)`` (column, row) sees
the ray ``R @ [(u - cx) / fx, (v - cy) / fy, 1]`` in the panorama frame,
with ``R`` from :func:`camera_to_panorama`::

    R = Rz(yaw) @ Ry(-pitch) @ R0 @ Rz(-roll)
    R0 = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]

``R0`` (all angles zero) looks along ``+X`` with the camera's up (``-y``)
along ``+Z`` and its right along ``-Y``.  Then

* ``yaw_deg``: azimuth of the optical axis, counter-clockwise seen from above,
  from ``+X`` towards ``+Y``: positive yaw turns the camera *left*; the view
  is centred on column ``(0.5 - yaw / 360) * W``;
* ``pitch_deg``: elevation of the optical axis above the horizon (positive
  looks up);
* ``roll_deg``: rotation about the optical axis; positive roll raises the
  camera's right side (the scene turns clockwise in the image).  With zero
  roll the horizon is level (the camera's x axis is horizontal).

Sampling
--------
:func:`project_panorama` interpolates with the clamped Catmull-Rom filter of
:mod:`.resample` (no output pixel outside the min/max of its 2x2 source
neighbourhood: no ringing, however hard the edge or bright the spot);
columns wrap, rows clamp at the poles.  Where an output pixel covers more
than one source pixel (small outputs, wide fields of view, high elevations
where the equirectangular columns crowd together), it is the mean of
``n x n`` sub-pixel samples on a regular grid over the pixel's area, ``n =
ceil(footprint)`` capped at :data:`MAX_SUPERSAMPLE`, with the footprint (the
longer image of the pixel's sides, in source pixels) from the mapping's
analytic Jacobian at the pixel centre.
"""

from __future__ import annotations

import math

import numpy as np

from .resample import sample_clamped

__all__ = [
    "MAX_SUPERSAMPLE",
    "camera_to_panorama",
    "default_camera",
    "directions_to_pixels",
    "pixel_rays",
    "project_panorama",
]

#: Cap of the per-axis sub-pixel count of :func:`project_panorama`.
MAX_SUPERSAMPLE = 8

_R0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def camera_to_panorama(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """``(3, 3)`` float64 rotation taking OpenCV camera directions to panorama directions.

    See the module docstring for the angles (degrees).  Its columns are the
    camera's right, down and forward axes in the panorama frame.
    """
    y, p, r = (math.radians(float(a)) for a in (yaw_deg, pitch_deg, roll_deg))
    return _rz(y) @ _ry(-p) @ _R0 @ _rz(-r)


def default_camera(width: int, height: int, fov_deg: float) -> tuple[float, float, float, float]:
    """``(fx, fy, cx, cy)`` in pixels: horizontal field of view ``fov_deg``
    across the image's outer edges, square pixels, centred principal point
    ``((width - 1) / 2, (height - 1) / 2)``."""
    f = width / 2.0 / math.tan(math.radians(fov_deg) / 2.0)
    return f, f, (width - 1) / 2.0, (height - 1) / 2.0


def pixel_rays(u: np.ndarray, v: np.ndarray, fx: float, fy: float, cx: float, cy: float,
               R: np.ndarray) -> np.ndarray:
    """Unnormalised panorama-frame rays ``R @ [(u - cx) / fx, (v - cy) / fy, 1]``.

    ``u, v``: same-shape float arrays (pixel centre coordinates, column and
    row).  Returns shape ``u.shape + (3,)``, float32 if both are float32
    (what :func:`project_panorama` uses: ~1e-4 px accuracy), else float64.
    """
    u, v = np.asarray(u), np.asarray(v)
    dtype = np.float32 if u.dtype == np.float32 and v.dtype == np.float32 else np.float64
    R = np.asarray(R, dtype=np.float64)
    a = ((u - cx) / fx).astype(dtype, copy=False)
    b = ((v - cy) / fy).astype(dtype, copy=False)
    return a[..., None] * R[:, 0].astype(dtype) + b[..., None] * R[:, 1].astype(dtype) + R[:, 2].astype(dtype)


def directions_to_pixels(d: np.ndarray, pano_w: int, pano_h: int) -> tuple[np.ndarray, np.ndarray]:
    """Panorama pixel coordinates of directions ``d`` (shape ``(..., 3)``, any length).

    Returns ``(col, row)``, each shape ``d.shape[:-1]`` (float32 for float32
    ``d``, else float64), in *centre* coordinates (pixel ``j`` centred at
    ``j``: the Blender formulas of the module docstring minus 1/2); ``col``
    in ``[-1/2, W - 1/2)``, ``row`` in ``[-1/2, H - 1/2]``.
    """
    d = np.asarray(d)
    if d.dtype != np.float32:
        d = d.astype(np.float64)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    rho = np.hypot(x, y)
    col = (0.5 - _atan2(y, x) / (2.0 * np.pi)) * pano_w
    col = np.mod(col, pano_w) - 0.5
    row = (0.5 - _atan2(z, rho) / np.pi) * pano_h - 0.5
    return col, row


def _atan2(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``np.arctan2`` in the inputs' dtype, computed in float64 for float32 inputs: numpy 1.x's
    float32 arctan2 gives results that depend on where its arrays lie in memory (its vector
    and scalar paths differ in the last bit), so the same view could get another background
    from one run to the next; float64, rounded to float32, is the same everywhere."""
    if y.dtype == np.float32 and x.dtype == np.float32:
        return np.arctan2(y.astype(np.float64), x.astype(np.float64)).astype(np.float32)
    return np.arctan2(y, x)


def _footprint(d: np.ndarray, du: np.ndarray, dv: np.ndarray, pano_w: int, pano_h: int) -> np.ndarray:
    """Source pixels per output pixel: the longer of the images of the pixel's
    sides (``du``, ``dv``: ray derivatives along u and v, shape (3,)) under the
    equirectangular map, at rays ``d`` (shape (..., 3))."""
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    rho2 = np.maximum(x * x + y * y, np.finfo(d.dtype).tiny)
    rho = np.sqrt(rho2)
    n2 = rho2 + z * z
    sides = []
    for t in (du, dv):
        dcol = -pano_w / (2.0 * np.pi) * (x * t[1] - y * t[0]) / rho2
        drho = (x * t[0] + y * t[1]) / rho
        drow = -pano_h / np.pi * (rho * t[2] - z * drho) / n2
        sides.append(np.hypot(dcol, drow))
    return np.maximum(sides[0], sides[1])


def project_panorama(pano: np.ndarray, fx: float, fy: float, cx: float, cy: float,
                     width: int, height: int, R: np.ndarray,
                     *, max_supersample: int = MAX_SUPERSAMPLE) -> np.ndarray:
    """What a pinhole camera sees of an equirectangular panorama.

    Parameters
    ----------
    pano : (H, W, C) float
        Equirectangular image in Blender's convention (module docstring),
        any values (HDR: nothing is clipped).
    fx, fy, cx, cy : float
        OpenCV intrinsics in output pixels (centres at integers).
    width, height : int
        Output size in pixels.
    R : (3, 3)
        Camera-to-panorama rotation (:func:`camera_to_panorama`).
    max_supersample : int
        Cap of the sub-pixel grid side ``n`` where the view minifies.

    Returns
    -------
    (height, width, C) float32; every value is a clamped Catmull-Rom sample
    (or a mean of such samples), so it lies within the range of the source
    pixels it comes from.
    """
    width, height = int(width), int(height)
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    out = project_pixels(pano, fx, fy, cx, cy, u.ravel(), v.ravel(), R, max_supersample=max_supersample)
    return out.reshape(height, width, out.shape[1])


def project_pixels(pano: np.ndarray, fx: float, fy: float, cx: float, cy: float, u: np.ndarray,
                   v: np.ndarray, R: np.ndarray, *, max_supersample: int = MAX_SUPERSAMPLE) -> np.ndarray:
    """:func:`project_panorama` at the pixel centres ``(u, v)`` (columns, rows; any shape,
    flattened) only: the same rays, footprints, sub-pixel grids and clamped Catmull-Rom samples,
    so each value equals the whole image's at that pixel, bit for bit. Returns ``(n, C)``
    float32. The generator projects only the pixels its object leaves uncovered, and verify
    its sampled ones."""
    pano = np.ascontiguousarray(pano, dtype=np.float32)
    ph, pw, nc = pano.shape
    R = np.asarray(R, dtype=np.float64)
    u, v = np.asarray(u, dtype=np.float32).ravel(), np.asarray(v, dtype=np.float32).ravel()
    rays = pixel_rays(u, v, fx, fy, cx, cy, R)
    n = np.ceil(_footprint(rays, R[:, 0] / fx, R[:, 1] / fy, pw, ph) - 1e-9)
    n = np.clip(n, 1, max(1, int(max_supersample))).astype(np.int64)
    out = np.empty((u.size, nc), dtype=np.float32)
    one = n == 1
    if one.all():  # the usual case (magnified everywhere): no selection copies
        col, row = directions_to_pixels(rays, pw, ph)
        out[:] = sample_clamped(pano, col, row, wrap_x=True)
    elif one.any():
        col, row = directions_to_pixels(rays[one], pw, ph)
        out[one] = sample_clamped(pano, col, row, wrap_x=True)
    for k in np.unique(n[~one]):
        sel = np.flatnonzero(n == k)
        offsets = (np.arange(k) + 0.5) / k - 0.5
        acc = np.zeros((sel.size, nc), dtype=np.float32)
        for oy in offsets:
            for ox in offsets:
                col, row = directions_to_pixels(pixel_rays(u[sel] + ox, v[sel] + oy, fx, fy, cx, cy, R), pw, ph)
                acc += sample_clamped(pano, col, row, wrap_x=True)
        out[sel] = acc / np.float32(k * k)
    return out
