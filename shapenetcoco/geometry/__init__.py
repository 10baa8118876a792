"""Pure geometry on numpy arrays: cameras, projection, DLT, the Chamfer distance, sRGB.
"""
