"""Opening a background source by kind, folder or recorded description."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterable, Mapping

from .base import BackgroundError, BackgroundSource
from .panoramas import BundledPanoramas
from .photos import PhotoFolder, SkimagePhotos
from .white import White


def open_source(
    kind_or_path: str | os.PathLike | Mapping[str, Any] | None = None,
    *,
    coco_annotations: str | os.PathLike | None = None,
    exclude_names: Iterable[str] = (),
) -> BackgroundSource:
    """Open a background source.

    ``kind_or_path``:

    * ``None`` or ``"panoramas"`` -> :class:`BundledPanoramas`
    * ``"white"`` -> :class:`White`
    * ``"skimage"`` -> :class:`SkimagePhotos`
    * an existing folder -> :class:`PhotoFolder` (with ``coco_annotations``
      and ``exclude_names``)
    * a dict from :meth:`BackgroundSource.describe` -> the same source,
      reopened for :meth:`~BackgroundSource.load` (photo folders lazily: no
      rescan or annotation parsing until :meth:`~BackgroundSource.choose`;
      bundled panoramas / skimage photos fall back to this installation's
      copy when the recorded folder does not exist).

    Raises :class:`BackgroundError` for anything else.
    """
    if isinstance(kind_or_path, Mapping):
        d = kind_or_path
        kind, root = d.get("kind"), d.get("root")
        if kind == "white":
            return White()
        # bundled data: the recorded folder if it exists here, else this installation's
        local = root if root and Path(root).is_dir() else None
        if kind == "panoramas":
            return BundledPanoramas(local)
        if kind == "skimage":
            return SkimagePhotos(root=local)
        if kind == "photos" and root:
            return PhotoFolder(root, d.get("coco_annotations"), d.get("exclude_names") or (), lazy=True)
        raise BackgroundError(f"cannot reopen background source from description {dict(d)!r}")
    if isinstance(kind_or_path, str) and kind_or_path in ("panoramas", "white", "skimage") or kind_or_path is None:
        if coco_annotations is not None or tuple(exclude_names):
            raise BackgroundError("coco_annotations / exclude_names apply only to a photo folder")
        if kind_or_path == "white":
            return White()
        if kind_or_path == "skimage":
            return SkimagePhotos()
        return BundledPanoramas()
    if isinstance(kind_or_path, (str, os.PathLike)):
        p = Path(kind_or_path).expanduser()
        if p.is_dir():
            return PhotoFolder(p, coco_annotations, exclude_names)
        raise BackgroundError(
            f"unknown background source {os.fspath(kind_or_path)!r}: expected 'panoramas', 'white', "
            "'skimage' or an existing folder of photos"
        )
    raise BackgroundError(f"unknown background source {kind_or_path!r}")
