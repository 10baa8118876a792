"""Photo sources: :class:`PhotoFolder` (any folder of photos, optionally
COCO-filtered) and :class:`SkimagePhotos` (the photos in scikit-image's wheel).

Images are loaded as ``(height, width, 3)`` float32 linear RGB in [0, 1];
8/16-bit photos are decoded with the exact sRGB EOTF and resampled in linear
light, in one step, with the ringing-free filter of :mod:`.resample` (no
output pixel outside the min/max of its source neighbourhood; nothing clipped
before filtering).  Crops smaller than the output are upscaled (once), and
:meth:`~.base.BackgroundSource.choose_loaded` warns about it.  A folder may
hold a ``LICENSES.json`` (``{relative path: licence}``, as
:func:`.wallpapers.fetch_wallpapers` writes): :meth:`PhotoFolder.describe`
then summarises the licences of the photos it uses.  ``skimage`` is located
with :func:`importlib.util.find_spec`, never imported.
"""

from __future__ import annotations

import importlib.util
import math
import os
import warnings
from pathlib import Path, PurePosixPath
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from ...dataset.jsonfile import read_json
from .base import (
    PHOTO_EXTENSIONS,
    PHOTO_SCALE_RANGE,
    SKIMAGE_PHOTO_NAMES,
    BackgroundError,
    BackgroundSource,
    _aspect_crop,
    _check_kind,
    _check_size,
    _margin,
    _safe_relpath,
)
from .coco import _load_coco
from .decode import _linear_block_reduce, _open_photo
from .resample import resize_box

#: File in a photo folder mapping photo paths (relative, POSIX) to their licence.
LICENSES_FILE = "LICENSES.json"


def _scan_photos(root: Path) -> list[str]:
    """Sorted POSIX relative paths of photos under ``root`` (recursive).

    Uses ``os.scandir`` only (no file is opened).  Hidden entries (names starting with ``.``,
    e.g. macOS ``._x.jpg`` forks) are skipped.  The rule of ``--meshes``
    (:mod:`shapenetcoco.sources.meshfolder`): a symlinked folder is not followed, and a
    photo that is a link resolving outside ``root`` is skipped; each kind is said in one
    warning with its count and an example (:func:`_say_skipped`).  Links inside ``root`` are
    used.
    """
    top = os.path.realpath(root)
    found: list[str] = []
    folder_links: list[str] = []
    out_links: list[tuple[str, str]] = []
    stack: list[tuple[str, str]] = [(os.fspath(root), "")]
    while stack:
        folder, prefix = stack.pop()
        try:
            with os.scandir(folder) as it:
                entries = list(it)
        except OSError:
            continue
        for e in entries:
            name = e.name
            if name.startswith("."):
                continue
            try:
                if e.is_dir(follow_symlinks=False):
                    stack.append((e.path, prefix + name + "/"))
                elif e.is_symlink() and e.is_dir():
                    folder_links.append(prefix + name)
                elif e.is_file() and os.path.splitext(name)[1].lower() in PHOTO_EXTENSIONS:
                    real = os.path.realpath(e.path) if e.is_symlink() else None
                    if real is not None and not _inside(real, top):
                        out_links.append((prefix + name, real))
                    else:
                        found.append(prefix + name)
            except OSError:
                continue
    _say_skipped(root, sorted(folder_links), sorted(out_links))
    found.sort()
    return found


def _inside(path: str, top: str) -> bool:
    return path == top or path.startswith(top.rstrip(os.sep) + os.sep)


def _say_skipped(root: Path, folder_links: list[str], out_links: list[tuple[str, str]]) -> None:
    """One warning per kind of entry the scan of ``root`` left out: symlinked folders, and
    photo links that resolve outside ``root`` (``(relative path, target)``)."""
    if folder_links:
        warnings.warn(f"background photo folder {str(root)!r}: not following {len(folder_links)} symlinked "
                      f"folder(s) (e.g. {folder_links[0]!r}); put the photos themselves inside it")
    if out_links:
        rel, real = out_links[0]
        warnings.warn(f"background photo folder {str(root)!r}: skipped {len(out_links)} photo link(s) that "
                      f"resolve outside it (e.g. {rel!r} -> {real!r}); copy the photos into the folder")


class PhotoFolder(BackgroundSource):
    """Photos from a folder, searched recursively.

    Parameters
    ----------
    root : path
        Folder of photos (``.jpg .jpeg .png .bmp .webp``, any case; hidden
        files skipped; symlinked folders not followed, photo links that
        resolve outside the folder skipped, each kind said in one warning;
        :meth:`load` refuses a path that resolves outside it).  Listing uses
        ``os.scandir`` only, so a COCO
        ``train2017`` folder (118k files) lists in well under a second;
        files are opened only by :meth:`load` (and by :meth:`choose` for the
        header, when given the output size).  Paths are sorted for
        determinism.
    coco_annotations : path, optional
        COCO ``instances_*.json``.  Photos are matched to its ``images`` by
        ``file_name`` (the path relative to ``root``, or else the base
        name).  Photos with an annotation of a category whose ``name`` is in
        ``exclude_names`` are dropped, and so are photos the file does not
        list (their content is unknown).  Malformed files, and excluded
        names that are not categories of the file, raise
        :class:`BackgroundError`.
    exclude_names : sequence of str
        COCO category names to avoid, e.g. ``("car", "truck", "bus")``.
    include : sequence of str, optional
        Use exactly these relative paths (those that exist) instead of
        scanning.
    lazy : bool
        Defer the scan (and annotation filtering) until first needed; used
        when reopening a source only to :meth:`load` recorded specs.

    Specs: ``{"kind", "path", "scale", "u", "v", "flip"}`` plus, when
    :meth:`choose` is given the output size and the header is readable,
    ``"image_size": [W, H]`` and ``"crop": [x0, y0, x1, y1]`` (displayed
    source pixels).  The crop has the output's aspect ratio, a side of
    ``scale`` (0.6-1.0) times the largest such crop, and position ``(u, v)``
    in [0, 1] of the slack.

    When the folder holds a ``LICENSES.json`` (``{"relative/path.jpg":
    "CC-BY-SA-3.0", ...}``), :meth:`describe` adds ``"licences"``: the
    number of used photos per licence (``"unknown"`` for photos it does not
    list), so the dataset records them.
    """

    kind = "photos"
    #: Whether :meth:`load` refuses an image whose path resolves outside :attr:`root`.
    contained = True

    def __init__(
        self,
        root: str | os.PathLike,
        coco_annotations: str | os.PathLike | None = None,
        exclude_names: Iterable[str] = (),
        *,
        include: Sequence[str] | None = None,
        lazy: bool = False,
    ):
        self.root = Path(root).expanduser().absolute()
        if not self.root.is_dir():
            raise BackgroundError(f"background photo folder {self.root} does not exist or is not a folder")
        self.coco_annotations = None if coco_annotations is None else Path(coco_annotations).expanduser().absolute()
        if isinstance(exclude_names, str):
            exclude_names = (exclude_names,)
        self.exclude_names = tuple(sorted(set(exclude_names)))
        if self.exclude_names and self.coco_annotations is None:
            raise BackgroundError(
                f"exclude_names {list(self.exclude_names)} need coco_annotations (a COCO instances_*.json)"
            )
        self._include = None if include is None else list(include)
        self._files: list[str] | None = None
        self._stats: dict[str, int] = {}
        if not lazy:
            self._scan()

    # -- listing ------------------------------------------------------------
    def _scan(self) -> list[str]:
        if self._files is not None:
            return self._files
        if self._include is not None:
            files = sorted(
                PurePosixPath(p).as_posix() for p in self._include if self.root.joinpath(*PurePosixPath(p).parts).is_file()
            )
        else:
            files = _scan_photos(self.root)
        stats = {"n_found": len(files)}
        if self.coco_annotations is not None:
            listed, excluded = _load_coco(self.coco_annotations, self.exclude_names)
            kept, n_unlisted, n_excluded = [], 0, 0
            for rel in files:
                key = rel if rel in listed else rel.rsplit("/", 1)[-1]
                if key not in listed:
                    n_unlisted += 1
                elif key in excluded:
                    n_excluded += 1
                else:
                    kept.append(rel)
            if files and n_unlisted == len(files):
                raise BackgroundError(
                    f"none of the {len(files)} images in {self.root} are listed in the COCO annotation "
                    f"file {self.coco_annotations} (wrong split?)"
                )
            stats.update(n_excluded=n_excluded, n_unlisted=n_unlisted)
            files = kept
        if not files:
            extra = f" (after excluding {list(self.exclude_names)})" if stats.get("n_found") else ""
            raise BackgroundError(
                f"no images found in {self.root}{extra}; expected {', '.join(sorted(PHOTO_EXTENSIONS))} files"
            )
        self._files, self._stats = files, stats
        return files

    @property
    def files(self) -> list[str]:
        """Sorted POSIX paths (relative to :attr:`root`) of the usable photos."""
        return self._scan()

    def __len__(self) -> int:
        return len(self._scan())

    def describe(self) -> dict:
        files = self._scan()
        d = {"kind": self.kind, "root": str(self.root), "n_images": len(files)}
        if self.coco_annotations is not None:
            d.update(
                coco_annotations=str(self.coco_annotations),
                exclude_names=list(self.exclude_names),
                n_found=self._stats.get("n_found", len(files)),
                n_excluded=self._stats.get("n_excluded", 0),
                n_unlisted=self._stats.get("n_unlisted", 0),
            )
        licences = self._licences(files)
        if licences is not None:
            d["licences"] = licences
        return d

    def _licences(self, files: Sequence[str]) -> dict[str, int] | None:
        """``{licence: number of photos}`` from the folder's ``LICENSES.json``, or None without one."""
        path = self.root / LICENSES_FILE
        if not path.is_file():
            return None
        table = read_json(path, BackgroundError)
        if not isinstance(table, dict) or not all(isinstance(v, str) for v in table.values()):
            raise BackgroundError(f"licence table {path} must be a JSON object of relative path -> licence name")
        counts: dict[str, int] = {}
        for rel in files:
            name = table.get(rel, "unknown")
            counts[name] = counts.get(name, 0) + 1
        return dict(sorted(counts.items()))

    # -- choose / load --------------------------------------------------------
    def choose(self, rng: np.random.Generator, width: int | None = None, height: int | None = None,
               intrinsics: Any = None) -> dict:
        """See :meth:`.BackgroundSource.choose`; ``intrinsics`` is ignored (a photo is not a view)."""
        files = self._scan()
        idx = int(rng.integers(len(files)))
        scale = float(rng.uniform(*PHOTO_SCALE_RANGE))
        u = float(rng.random())
        v = float(rng.random())
        flip = bool(rng.random() < 0.5)
        spec = {"kind": self.kind, "path": files[idx], "scale": scale, "u": u, "v": v, "flip": flip}
        if width is not None and height is not None:
            w, h = _check_size(width, height)
            size = self._displayed_size(self.root.joinpath(*PurePosixPath(files[idx]).parts))
            if size is not None:
                spec["image_size"] = [size[0], size[1]]
                spec["crop"] = _aspect_crop(size[0], size[1], w, h, scale, u, v)
        return spec

    @staticmethod
    def _displayed_size(path: Path) -> tuple[int, int] | None:
        """``(W, H)`` after EXIF orientation, from the header; None if unreadable."""
        from PIL import Image

        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                with Image.open(path) as im:
                    w, h = im.size
                    try:
                        orientation = int(im.getexif().get(0x0112, 1) or 1)
                    except Exception:
                        orientation = 1
        except Exception:
            return None
        return (h, w) if orientation in (5, 6, 7, 8) else (w, h)

    def load(self, spec: Mapping[str, Any], width: int, height: int) -> np.ndarray:
        """Crop, resize (ringing-free, in linear light) and flip a photo.

        Returns ``(height, width, 3)`` float32 linear RGB in [0, 1].  Grey,
        palette, alpha (over white), CMYK, 16-bit and EXIF-rotated photos are
        converted; unreadable, truncated, tiny (< :data:`MIN_SIDE` px) or
        oversized (> :data:`MAX_PIXELS`) ones raise :class:`BackgroundError`.
        """

        _check_kind(spec, self.kind)
        width, height = _check_size(width, height)
        path = _safe_relpath(spec, self.root)
        real = os.path.realpath(path)
        if self.contained and not _inside(real, os.path.realpath(self.root)):
            raise BackgroundError(f"background image {path} resolves to {real}, outside the photo folder "
                                  f"{self.root}")

        def crop_for_size(full_w: int, full_h: int):
            if spec.get("crop") is not None:
                c = spec["crop"]
                try:
                    c = [float(t) for t in c]
                except (TypeError, ValueError):
                    c = []
                if len(c) != 4 or not all(math.isfinite(t) for t in c):
                    raise BackgroundError(f"bad crop {spec['crop']!r} in background spec for {path}")
                return c
            try:
                scale, u, v = float(spec.get("scale", 1.0)), float(spec.get("u", 0.5)), float(spec.get("v", 0.5))
            except (TypeError, ValueError):
                raise BackgroundError(f"bad crop parameters in background spec for {path}: {dict(spec)!r}") from None
            return _aspect_crop(full_w, full_h, width, height, scale, u, v)

        im, crop, (sx, sy) = _open_photo(path, width, height, crop_for_size)
        # crop in decoded pixels
        x0, y0, x1, y1 = crop[0] * sx, crop[1] * sy, crop[2] * sx, crop[3] * sy
        m = _margin(x1 - x0, y1 - y0, width, height)
        bx0, by0 = max(0, int(math.floor(x0)) - m), max(0, int(math.floor(y0)) - m)
        bx1, by1 = min(im.size[0], int(math.ceil(x1)) + m), min(im.size[1], int(math.ceil(y1)) + m)
        try:
            # pre-reduce (box filter, in linear light) to about 2x the output or more
            k = max(1, int(min((x1 - x0) / width, (y1 - y0) / height) // 2))
            lin = _linear_block_reduce(im, (bx0, by0, bx1, by1), k)
        except Exception as exc:
            raise BackgroundError(f"background image {path} cannot be decoded: {type(exc).__name__}: {exc}") from None
        box = ((x0 - bx0) / k, (y0 - by0) / k, (x1 - bx0) / k, (y1 - by0) / k)
        out = resize_box(lin, box, width, height)
        if out.shape[2] == 1:
            out = np.repeat(out, 3, axis=2)
        if spec.get("flip"):
            out = out[:, ::-1]
        return np.ascontiguousarray(np.clip(out, 0.0, 1.0), dtype=np.float32)


    def load_warnings(self, spec: Mapping[str, Any], width: int, height: int) -> list[str]:
        """A warning when the photo's crop is smaller than the output (it is upscaled)."""
        try:
            x0, y0, x1, y1 = (float(t) for t in spec["crop"])
            factor = max(width / (x1 - x0), height / (y1 - y0))
        except (KeyError, TypeError, ValueError, ZeroDivisionError):
            return []
        if not factor > 1.0 + 1e-9:
            return []
        size = spec.get("image_size")
        whole = f"{size[0]}x{size[1]}" if isinstance(size, (list, tuple)) and len(size) == 2 else "?"
        return [f"background photo {spec.get('path')!r} is {whole} (crop {x1 - x0:.0f}x{y1 - y0:.0f}), "
                f"upscaled by {factor:.2f}x to {width}x{height}"]


def _find_skimage_data() -> Path:
    spec = importlib.util.find_spec("skimage")
    if spec is None or not spec.submodule_search_locations:
        raise BackgroundError("scikit-image is not installed; its bundled photos are unavailable")
    for loc in spec.submodule_search_locations:
        d = Path(loc) / "data"
        if d.is_dir():
            return d
    raise BackgroundError(f"scikit-image's data folder was not found in {list(spec.submodule_search_locations)}")


class SkimagePhotos(PhotoFolder):
    """The colour photos shipped in scikit-image's wheel (``skimage/data``).

    A :class:`PhotoFolder` rooted at ``<skimage>/data`` restricted to
    :data:`SKIMAGE_PHOTO_NAMES` (astronaut, chelsea, coffee, Hubble deep
    field, motorcycle left/right, rocket); ``skimage`` is located with
    ``importlib.util.find_spec`` and never imported.  Specs have
    ``kind = "skimage"``.
    """

    kind = "skimage"
    contained = False  # a package's data folder, used as installed (a distribution may link its files)

    def __init__(self, names: Sequence[str] = SKIMAGE_PHOTO_NAMES, *, root: str | os.PathLike | None = None):
        super().__init__(_find_skimage_data() if root is None else root, include=list(names))

    def describe(self) -> dict:
        """As a photo folder, but scikit-image's own folder is named by package, not by path."""
        d = super().describe()
        try:
            if Path(self.root).resolve() == _find_skimage_data().resolve():
                d["root"] = "skimage:data"
        except BackgroundError:
            pass
        return d
