"""shapenetcoco: regenerate the ShapeNetCOCO / ShapeNetPlain NOCS and X-NOCS datasets.

The package is pure Python and never imports ``bpy``; all Blender code lives in
``blender_scripts/`` and is driven through JSON job files (see ``pipeline/plan.py``).
"""

__version__ = "0.1.0"
