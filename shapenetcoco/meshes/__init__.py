"""Mesh inputs made ready for Blender: reading any format, the canonical OBJ/MTL,
materials and textures, the NOCS transform.
"""
