"""Wavefront OBJ / MTL / PNG output of a ``ProceduralModel`` and the closedness check."""

from __future__ import annotations

import pathlib

import numpy as np
from PIL import Image

from .mesh import ProceduralModel


def write_obj(model: ProceduralModel, folder: pathlib.Path) -> pathlib.Path:
    """Write ``folder/model.obj``, ``model.mtl`` and ``texture.png``; return the OBJ path.

    Standard Wavefront OBJ (``v``, ``vt``, ``f v/vt``, 1-based, one material
    ``body``), numbers as ``%.6f``: output is byte-deterministic.
    """
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)

    Image.fromarray(np.ascontiguousarray(model.texture), "RGB").save(
        folder / "texture.png", format="PNG", compress_level=6
    )
    (folder / "model.mtl").write_text(
        "# shapenetcoco procedural material\n"
        "newmtl body\n"
        "Ka 0.000000 0.000000 0.000000\n"
        "Kd 1.000000 1.000000 1.000000\n"
        "Ks 0.000000 0.000000 0.000000\n"
        "Ns 10.000000\n"
        "d 1.000000\n"
        "illum 1\n"
        "map_Kd texture.png\n",
        encoding="ascii",
        newline="\n",
    )

    vt_index: dict[str, int] = {}
    vt_lines: list[str] = []
    corner_vt = np.empty(model.uvs.shape[0] * 3, dtype=np.int64)
    for k, (u, v) in enumerate(model.uvs.reshape(-1, 2).tolist()):
        text = "vt %.6f %.6f" % (u, v)
        idx = vt_index.get(text)
        if idx is None:
            idx = len(vt_lines) + 1
            vt_index[text] = idx
            vt_lines.append(text)
        corner_vt[k] = idx
    corner_vt = corner_vt.reshape(-1, 3)

    lines = [
        f"# shapenetcoco procedural model {model.model_id} ({model.category})",
        f"# parts: {' '.join(model.parts)}",
        "mtllib model.mtl",
        f"o {model.model_id}",
    ]
    lines += ["v %.6f %.6f %.6f" % tuple(p) for p in model.vertices.tolist()]
    lines += vt_lines
    lines += ["usemtl body", "s off"]
    fv = (model.faces + 1).tolist()
    ft = corner_vt.tolist()
    lines += [
        f"f {a}/{ta} {b}/{tb} {c}/{tc}" for (a, b, c), (ta, tb, tc) in zip(fv, ft)
    ]
    path = folder / "model.obj"
    path.write_text("\n".join(lines) + "\n", encoding="ascii", newline="\n")
    return path


def is_closed_oriented(faces: np.ndarray) -> bool:
    """True if every directed edge of ``faces`` (m, 3) has exactly one opposite twin.

    That is: the mesh is closed (watertight, 2-manifold along edges) and its
    winding is consistent.
    """
    f = np.asarray(faces, dtype=np.int64)
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    n = int(f.max()) + 1
    fwd = edges[:, 0] * n + edges[:, 1]
    rev = edges[:, 1] * n + edges[:, 0]
    if len(np.unique(fwd)) != len(fwd):
        return False
    return bool(np.array_equal(np.sort(fwd), np.sort(rev)))
