"""Pinhole cameras: intrinsics, look-at poses, sampling per variant, Unity convention.

Conventions (the data contract, docs/format.md "Camera.json"):

- World frame = the model file's frame (ShapeNetCore: +Y up).
- ``world_to_camera`` is a 4x4 rigid transform in the OpenCV convention:
  camera x right, y down, z forward; ``x_cam = R @ x_world + t``.
- ``K`` is 3x3 with pixel centres at integer coordinates (OpenCV): pixel
  (row v, column u) sees the ray ``K^-1 [u, v, 1]``.
- "position"/"rotation" (the only keys of CameraPose.json) follow the original
  X-NOCS data, as the authors' readers take them (tk3dv
  ``CameraExtrinsics.deserialize``, xnocs ``NOCSEval``): Unity's left-handed world
  is the NOCS-centred frame with x negated, ``u = S @ (x_world - centre) / diagonal``
  with ``S = diag(-1, 1, 1)`` (object at the origin, unit bounding-box diagonal:
  the ``nocs - 0.5`` coordinates); Unity camera = x right, y up, z forward
  (``C = diag(1, -1, 1)`` from OpenCV's camera axes). "position" is the camera
  centre in Unity world coordinates; "rotation" is the unit quaternion
  (w, x, y, z) of the camera-to-world rotation in Unity frames,
  ``S @ R_c2w @ C`` (a proper rotation: both flips have determinant -1).
  docs/design.md "CameraPose.json and the original readers" derives what the authors'
  readers recover from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

UNITY_WORLD = np.diag([-1.0, 1.0, 1.0])
UNITY_CAMERA = np.diag([1.0, -1.0, 1.0])


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels; ``fx == fy``, no skew (what Blender can render exactly)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def half_fov(self) -> tuple[float, float, float, float]:
        """Angles (radians) from the optical axis to the left, right, top and bottom image edges."""
        left = math.atan((self.cx + 0.5) / self.fx)
        right = math.atan((self.width - 0.5 - self.cx) / self.fx)
        top = math.atan((self.cy + 0.5) / self.fy)
        bottom = math.atan((self.height - 0.5 - self.cy) / self.fy)
        return left, right, top, bottom

    def to_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy, "K": self.K.tolist()}


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """(4, 4) OpenCV world_to_camera for a camera at ``eye`` looking at ``target``, no roll."""
    eye = np.asarray(eye, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - eye
    forward /= np.linalg.norm(forward)
    up = np.asarray(up, dtype=np.float64)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:  # looking straight up or down: pick any right
        right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    w2c = np.eye(4)
    w2c[:3, :3] = R
    w2c[:3, 3] = -R @ eye
    return w2c


def spherical_eye(target: np.ndarray, azimuth_deg: float, elevation_deg: float, distance: float) -> np.ndarray:
    """Camera centre on a sphere around ``target``; azimuth 0 looks at the front (-Z) of a
    ShapeNet v2 model from its front, increasing counter-clockwise seen from above (+Y)."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    offset = np.array([math.sin(az) * math.cos(el), math.sin(el), -math.cos(az) * math.cos(el)])
    return np.asarray(target, dtype=np.float64) + distance * offset


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of a (4, 4) rigid transform."""
    R, t = T[:3, :3], T[:3, 3]
    inv = np.eye(4)
    inv[:3, :3] = R.T
    inv[:3, 3] = -R.T @ t
    return inv


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(4,) unit quaternion (w, x, y, z), w >= 0, of a (3, 3) rotation matrix."""
    m = np.asarray(R, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def quaternion_to_matrix(q) -> np.ndarray:
    """(3, 3) rotation of a quaternion (w, x, y, z) (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def to_unity(world_to_camera: np.ndarray, centre, diagonal: float) -> dict:
    """CameraPose.json: {"position": {x, y, z}, "rotation": {w, x, y, z}} of an OpenCV
    (4, 4) ``world_to_camera`` in the model frame, for the instance's NOCS transform
    (``centre`` (3,), ``diagonal``, model units)."""
    c2w = invert_rigid(np.asarray(world_to_camera, dtype=np.float64))
    position = UNITY_WORLD @ ((c2w[:3, 3] - np.asarray(centre, dtype=np.float64)) / float(diagonal))
    q = matrix_to_quaternion(UNITY_WORLD @ c2w[:3, :3] @ UNITY_CAMERA)
    return {"position": dict(zip("xyz", map(float, position))),
            "rotation": dict(zip("wxyz", map(float, q)))}


def from_unity(pose: dict, centre, diagonal: float) -> np.ndarray:
    """(4, 4) OpenCV world_to_camera in the model frame from CameraPose.json's keys."""
    p = np.array([pose["position"][k] for k in "xyz"], dtype=np.float64)
    q = [pose["rotation"][k] for k in "wxyz"]
    c2w = np.eye(4)
    c2w[:3, :3] = UNITY_WORLD @ quaternion_to_matrix(q) @ UNITY_CAMERA
    c2w[:3, 3] = (UNITY_WORLD @ p) * float(diagonal) + np.asarray(centre, dtype=np.float64)
    return invert_rigid(c2w)


def sphere_fits(intr: Intrinsics, distance: float, radius: float, margin: float = 0.0) -> bool:
    """Whether a sphere of ``radius`` centred on the optical axis at ``distance`` fits in the image."""
    if distance <= radius:
        return False
    half = math.asin(radius / distance)
    return half * (1.0 + margin) <= min(intr.half_fov())


def sample_view(rng: np.random.Generator, intr: Intrinsics, settings, diagonal: float,
                centre: np.ndarray) -> dict:
    """One random camera of a variant around a model.

    ``settings`` (``RenderSettings``): azimuth [lo, hi) and elevation [lo, hi) in degrees,
    distance [lo, hi) in units of the model's bounding-box diagonal, and
    jitter: the largest offset of the look-at point from the box centre, as a
    fraction of the room the bounding sphere leaves in the image (0 = centred).
    Returns the azimuth, elevation, distance (file units) and world_to_camera.
    """
    az = float(rng.uniform(*settings.azimuth))
    el = float(rng.uniform(*settings.elevation))
    lo, hi = settings.distance
    d_norm = float(rng.uniform(lo, hi)) if hi > lo else float(lo)
    distance = d_norm * diagonal
    target = np.asarray(centre, dtype=np.float64).copy()
    eye = spherical_eye(target, az, el, distance)
    w2c = look_at(eye, target)
    jitter = float(settings.jitter)
    if jitter > 0:
        # shift the look-at point sideways, keeping the bounding sphere (radius diag/2) in frame
        room = min(intr.half_fov()) - math.asin(min(0.5 / d_norm, 1.0))
        if room > 0:
            ang = rng.uniform(-1.0, 1.0, size=2) * room * jitter
            R = w2c[:3, :3]
            shift = distance * (math.tan(ang[0]) * R[0] + math.tan(ang[1]) * R[1])
            w2c = look_at(eye, target + shift)
    return {"azimuth": az, "elevation": el, "distance": distance, "distance_normalised": d_norm,
            "world_to_camera": w2c}


def lights_for_view(rng: np.random.Generator, w2c: np.ndarray, distance: float, diagonal: float,
                    settings) -> list[dict]:
    """Area lights placed in the camera's frame (key above-left/right, fill, rim) with random
    variation (``settings``: a ``RenderSettings``' lights and light_variation); returned in
    world coordinates as Blender matrices (light emits along its -Z)."""
    c2w = invert_rigid(w2c)
    centre_cam = np.array([0.0, 0.0, distance])
    specs = []
    variation = float(settings.light_variation)
    for base in settings.lights:
        direction = np.asarray(base["direction"], dtype=np.float64)  # camera frame, from object to light
        direction = direction / np.linalg.norm(direction)
        if variation > 0:
            direction = direction + rng.normal(0.0, variation, 3)
            direction /= np.linalg.norm(direction)
        light_distance = float(base.get("distance", 1.5)) * diagonal + 0.0
        pos_cam = centre_cam + direction * (light_distance + 0.5 * distance)
        pos = c2w[:3, :3] @ pos_cam + c2w[:3, 3]
        target = c2w[:3, :3] @ centre_cam + c2w[:3, 3]
        # Blender light: -Z toward the target, +Y roughly world up
        z = pos - target
        z /= np.linalg.norm(z)
        x = np.cross([0.0, 1.0, 0.0], z)
        if np.linalg.norm(x) < 1e-6:
            x = np.array([1.0, 0.0, 0.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        M = np.eye(4)
        M[:3, 0], M[:3, 1], M[:3, 2], M[:3, 3] = x, y, z, pos
        reach = float(np.linalg.norm(pos - target))
        energy = float(base["energy"]) * reach ** 2
        if variation > 0:
            energy *= float(np.exp(rng.normal(0.0, variation)))
        specs.append({"matrix_world": M.tolist(), "energy": energy,
                      "size": float(base.get("size", 0.5)) * diagonal,
                      "color": list(base.get("color", [1.0, 1.0, 1.0]))})
    return specs
