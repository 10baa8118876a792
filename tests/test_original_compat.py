"""The original X-NOCS code reads our data right.

The authors' two camera readers are re-implemented here from their documented steps
(tk3dv ``nocstools/datastructures.py`` ``CameraExtrinsics.deserialize``; xnocs
``noxray/eval/NOCSEval.py``'s camera evaluation with tk3dv's Gold Standard DLT and
``scipy.linalg.rq``), independently of ``shapenetcoco.geometry.cameras``, and applied to our
``CameraPose.json``: they must give back the camera of ``Camera.json`` in the
NOCS-centred frame. Also: the pose files hold only what the authors' training loop
json-dumps, every view's files have the same keys, and the loaders' cache files
survive a resume.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
import trimesh
from PIL import Image

from conftest import SMALL, instances, run_cli

E_X = np.array([1.0, 0.0, 0.0])


def quat2mat(q) -> np.ndarray:
    """transforms3d.quaternions.quat2mat: (w, x, y, z) -> 3x3."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def rot180(axis) -> np.ndarray:
    """transforms3d.axangles.axangle2mat(axis, pi) for a coordinate axis."""
    a = np.asarray(axis, dtype=np.float64)
    return 2.0 * np.outer(a, a) - np.eye(3)


def angle_deg(R1, R2) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R1.T @ R2) - 1) / 2, -1, 1))))


def tk3dv_read(pose: dict) -> tuple[np.ndarray, np.ndarray]:
    """tk3dv: P = position with x negated; q read as (w, x, -y, -z); R = quat2mat(q).T.
    Returns (camera centre, world-to-camera rotation) in tk3dv's frames: the NOCS-centred
    world, and a camera whose x and y are OpenCV's negated (tk3dv's ``backproject``)."""
    P = np.array([pose["position"][k] for k in "xyz"], dtype=np.float64)
    P[0] *= -1
    r = pose["rotation"]
    R = quat2mat([r["w"], r["x"], -r["y"], -r["z"]]).T
    return P, R


def their_extract(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    """tk3dv calibration.extractCameraParameters: (centre, R, Flip) of a 3x4 P."""
    a, b = p[:, :3], p[:, 3]
    c = -np.linalg.inv(a) @ b
    k, r = scipy.linalg.rq(a)
    k = k / k[-1, -1]
    flip = (k[0, 0] < 0) != (k[1, 1] < 0)
    return c, r, bool(flip)


def their_dlt(x: np.ndarray, X: np.ndarray) -> np.ndarray:
    """tk3dv's normalised DLT (HZ alg. 7.1, without the final Levenberg-Marquardt step)."""
    xo, Xo = x.mean(0), X.mean(0)
    ts = np.sqrt(2) / np.linalg.norm(x - xo, axis=1).mean()
    us = np.sqrt(3) / np.linalg.norm(X - Xo, axis=1).mean()
    t = np.array([[ts, 0, -xo[0] * ts], [0, ts, -xo[1] * ts], [0, 0, 1]])
    u = np.diag([us, us, us, 1.0])
    u[:3, 3] = -Xo * us
    xn, Xn = (x - xo) * ts, (X - Xo) * us
    rows = []
    for (px, py), (A, B, C) in zip(xn, Xn):
        rows.append([0, 0, 0, 0, -A, -B, -C, -1, py * A, py * B, py * C, py])
        rows.append([A, B, C, 1, 0, 0, 0, 0, -px * A, -px * B, -px * C, -px])
    p = np.linalg.svd(np.array(rows))[2][-1].reshape(3, 4)
    return np.linalg.inv(t) @ p @ u


def nocseval_compare(pose: dict, c_nocs: np.ndarray, r: np.ndarray, flip: bool) -> tuple[float, float]:
    """NOCSEval: the predicted centre (NOCS coordinates) minus 0.5, x negated, against
    "position"; R_gt = quat2mat(rotation).T against the predicted R (flip handling as
    theirs), compared on the transformed unit x axis. Returns (position error, degrees)."""
    P_pred = c_nocs - 0.5
    P_pred[0] *= -1
    q = [pose["rotation"][k] for k in "wxyz"]
    R_gt = quat2mat(q).T
    R_pred = r @ rot180([1, 0, 0])
    if not flip:
        R_pred = rot180([0, 1, 0]) @ R_pred
    P_gt = np.array([pose["position"][k] for k in "xyz"])
    return float(np.linalg.norm(P_gt - P_pred)), float(np.degrees(np.arccos(np.clip((R_gt @ E_X) @ (R_pred @ E_X), -1, 1))))


def flipped_projection(camera: dict) -> np.ndarray:
    """The exact 3x4 P of NOCSEval's correspondences: NOCS points -> image coordinates
    flipped as theirs (u' = W - u, v' = H - v)."""
    K = np.array(camera["K"])
    w2c = np.array(camera["world_to_camera"])
    centre, d = np.array(camera["nocs"]["centre"]), camera["nocs"]["diagonal"]
    to_world = np.eye(4)  # x_world = (X - 0.5) * d + centre
    to_world[:3, :3] *= d
    to_world[:3, 3] = centre - 0.5 * d
    F = np.array([[-1, 0, camera["width"]], [0, -1, camera["height"]], [0, 0, 1.0]])
    return F @ K @ w2c[:3] @ to_world


def views_of(out: Path):
    for record in instances(out):
        folder = out / record["split"] / record["synset"] / record["model_id"]
        for i in range(record["views"]):
            pose = json.loads((folder / f"frame_{i:08d}_CameraPose.json").read_text())
            camera = json.loads((folder / f"frame_{i:08d}_Camera.json").read_text())
            yield folder, i, pose, camera


@pytest.fixture(scope="module")
def offset_dataset(tmp_path_factory) -> Path:
    """A plain dataset of a mesh that is neither unit-sized nor centred (an offset, scaled box)."""
    root = tmp_path_factory.mktemp("offset")
    meshes = root / "meshes"
    meshes.mkdir()
    box = trimesh.creation.box(extents=(3.0, 1.2, 0.7))
    box.apply_translation((12.0, -4.0, 7.5))
    box.export(str(meshes / "offset_box.obj"))
    out = root / "out"
    run_cli("generate", out, "--meshes", meshes, "--category", "chairs", "--variant", "plain",
            "--views", "4", "--seed", "2", *SMALL, check=0)
    return out


@pytest.mark.blender
@pytest.mark.parametrize("which", ["procedural_dataset", "offset_dataset"])
def test_authors_readers_recover_the_camera(which, request):
    out = request.getfixturevalue(which)
    seen = 0
    for folder, _, pose, camera in views_of(out):
        assert sorted(pose) == ["position", "rotation"]
        w2c = np.array(camera["world_to_camera"])
        centre, d = np.array(camera["nocs"]["centre"]), camera["nocs"]["diagonal"]
        c_world = np.linalg.inv(w2c)[:3, 3]
        c_centred = (c_world - centre) / d  # the NOCS-centred frame: nocs - 0.5
        # tk3dv
        P, R = tk3dv_read(pose)
        assert np.linalg.norm(P - c_centred) < 1e-4
        assert angle_deg(R, np.diag([-1.0, -1.0, 1.0]) @ w2c[:3, :3]) < 0.01
        # NOCSEval, on the exact projection of the recorded camera
        c_nocs, r, flip = their_extract(flipped_projection(camera))
        pos_err, rot_err = nocseval_compare(pose, c_nocs, r, flip)
        assert pos_err < 1e-4 and rot_err < 0.01
        seen += 1
    assert seen >= 4
    if which == "offset_dataset":
        assert abs(d - np.linalg.norm((3.0, 1.2, 0.7))) < 1e-6 and np.linalg.norm(centre - (12, -4, 7.5)) < 1e-6


def test_nocseval_on_our_maps(procedural_dataset):
    """Their whole camera evaluation, DLT on our 8-bit NOCS maps included: small errors
    (quantisation and the tiny test images bound them), not the 180 degrees of a wrong frame."""
    pos, rot = [], []
    for folder, i, pose, camera in views_of(procedural_dataset):
        img = np.asarray(Image.open(folder / f"frame_{i:08d}_NOXRayTL_00.png").convert("RGB"))
        rows, cols = np.nonzero(np.any(img != 255, axis=-1))
        if len(rows) < 50:
            continue
        x = np.stack([img.shape[1] - cols, img.shape[0] - rows], 1).astype(np.float64)
        X = img[rows, cols].astype(np.float64) / 255.0
        c_nocs, r, flip = their_extract(their_dlt(x, X))
        p, a = nocseval_compare(pose, c_nocs, r, flip)
        pos.append(p)
        rot.append(a)
    assert len(rot) >= 3
    assert np.median(rot) < 5.0 and np.median(pos) < 0.2


def test_same_keys_in_every_view_and_collate(tmp_path, procedural_dataset):
    """Background warnings that happen on some views only still leave every view's files with
    the same keys; torch's default_collate takes a batch of poses and of sidecars."""
    torch = pytest.importorskip("torch", reason="torch is in the test extra on Python 3.11 only (its CPU build); "
                                "the 3.11 run of the suite checks this")
    from torch.utils.data import default_collate

    photos = tmp_path / "photos"
    photos.mkdir()
    rng = np.random.default_rng(0)
    for name in ("a.png", "b.png"):
        Image.fromarray((rng.random((90, 120, 3)) * 255).astype(np.uint8)).save(photos / name)
    Image.fromarray((rng.random((90, 120, 3)) * 255).astype(np.uint8)).save(photos / "whole.jpg")
    (photos / "broken.jpg").write_bytes((photos / "whole.jpg").read_bytes()[:400])  # a header, then nothing
    (photos / "whole.jpg").unlink()
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    trimesh.creation.icosphere(subdivisions=1).export(str(meshes / "ball.obj"))
    out = tmp_path / "out"
    run_cli("generate", out, "--meshes", meshes, "--category", "chairs", "--views", "12", "--seed", "1",
            "--backgrounds", photos, *SMALL, check=0)
    cameras = [c for _, _, _, c in views_of(out)]
    warned = [len(c["warnings"]) for c in cameras]
    assert max(warned) > 0 and min(warned) == 0, "the photos should warn on some views only"

    def keys(d, prefix=""):
        return sorted([prefix + k for k in d] + [x for k, v in d.items() if isinstance(v, dict)
                                                 for x in keys(v, prefix + k + ".")])

    assert len({tuple(keys(c)) for c in cameras}) == 1
    poses = [p for _, _, p, _ in views_of(out)] + [p for _, _, p, _ in views_of(procedural_dataset)]
    batch = default_collate(poses)
    assert batch["position"]["x"].shape == (len(poses),)
    json.dumps({k: {a: v.tolist() for a, v in d.items()} for k, d in batch.items()})  # what validate() does
    clean = [c for c in cameras if not c["warnings"]][:4]
    sidecars = default_collate(clean)
    assert isinstance(sidecars["K"], list) and torch.is_tensor(sidecars["width"])


@pytest.mark.blender
def test_cache_files_survive_resume_and_every_category_has_a_folder(tmp_path):
    out = tmp_path / "out"
    args = ["--categories", "cars,chairs,airplanes", "--limit", "1", "--views", "1", "--seed", "3", *SMALL]
    run_cli("generate", out, *args, check=0)
    for split in ("train", "val", "test"):
        assert sorted(p.name for p in (out / split).iterdir()) == ["02691156", "02958343", "03001627"]
    caches = [out / "train" / "glob.cache", out / "val" / "all_glob.cache"]
    caches += [p / "dirs.cache" for p in (out / "train").iterdir()]
    for path in caches:
        path.write_text("loader cache\n")
    (out / "test" / "02958343" / "notes").mkdir()
    (out / "test" / "02958343" / "notes" / "mine.txt").write_text("a user's file\n")
    run_cli("generate", out, *args, check=0)
    assert all(p.read_text() == "loader cache\n" for p in caches)
    assert (out / "test" / "02958343" / "notes" / "mine.txt").is_file()


@pytest.mark.blender
def test_resume_of_a_v1_dataset_is_refused(tmp_path):
    out = tmp_path / "old"
    run_cli("generate", out, "--limit", "1", "--views", "1", "--categories", "cars", *SMALL, check=0)
    meta = json.loads((out / "dataset.json").read_text())
    meta["format"] = "shapenetcoco-v1"
    (out / "dataset.json").write_text(json.dumps(meta))
    result = run_cli("generate", out, "--limit", "1", "--views", "1", "--categories", "cars", *SMALL)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "shapenetcoco-v1" in lines[0] and "shapenetcoco-v2" in lines[0]
    shutil.rmtree(out)
