"""shapenetcoco: regenerate the ShapeNetCOCO / ShapeNetPlain NOCS and X-NOCS datasets.

The package is pure Python and never imports ``bpy``; all Blender code lives in
``blender_scripts/`` and is driven through JSON job files (see ``pipeline/plan.py``).

``shapenetcoco.open_dataset(OUT)`` reads a dataset (``dataset/reader.py``, docs/reading.md);
it is imported when first used, so importing the package stays light (the Blender worker
imports it on its way to the job schema).
"""

__version__ = "0.1.0"
#: The public reading API: name -> the module that defines it (imported on first use).
LAZY = {"open_dataset": "shapenetcoco.dataset.reader"}


def __getattr__(name: str):
    """``shapenetcoco.open_dataset`` and the rest of :data:`LAZY`, imported when first asked for."""
    if name in LAZY:
        from .dataset import reader

        return getattr(reader, name)
    raise AttributeError(f"module 'shapenetcoco' has no attribute {name!r}")
