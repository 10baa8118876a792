"""From an item to a finished instance: the job (schema, defaults, pass names), plan,
build, composite, the executors, the Blender worker client and the driver of a run.
"""
