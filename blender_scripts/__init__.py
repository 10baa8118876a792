"""The code that runs inside Blender (``bpy``), shipped as ``shapenetcoco.blender_scripts``.

``shapenetcoco.pipeline.blender`` starts ``worker.py`` as a script in its own process; nothing in
the ``shapenetcoco`` package imports these modules, and importing this package imports
no bpy.
"""
