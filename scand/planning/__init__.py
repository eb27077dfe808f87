"""Planning: the planner plugin interface, the plugin registry, the offline runner and the
plan file. Pure maths and files: no asyncio, no Zenoh, no device I/O."""
