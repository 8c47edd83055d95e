"""The only layer of synthgen that imports ``bpy``: scene building and rendering inside a worker process."""
