"""Print which Cycles GPU kinds this machine has, as one JSON line: {"CUDA": [...], "OPTIX": [...]}."""

import json
import os
import sys

import bpy

protocol = os.fdopen(os.dup(1), "w")
os.dup2(2, 1)
prefs = bpy.context.preferences.addons["cycles"].preferences
found = {}
for kind in ("CUDA", "OPTIX", "HIP", "ONEAPI", "METAL"):
    try:
        prefs.compute_device_type = kind
    except TypeError:
        continue
    prefs.get_devices()
    found[kind] = [d.name for d in prefs.devices if d.type == kind]
protocol.write(json.dumps(found) + "\n")
protocol.flush()
sys.exit(0)
