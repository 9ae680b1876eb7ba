"""lumenpose transport over zenoh: wire codec, topics, processes, logs, the ``lumenpose`` CLI.

- ``codec``: the versioned binary wire format (schema in its docstring).
- ``topics``: key expressions; ``session``: zenoh configuration.
- ``nodes``: simulated publisher, fusion node, recorder, replay.
- ``logs``: MCAP writing/reading; ``smooth``: offline smoothing.
- ``demo``: ``lumenpose demo``; ``cli``: the command line.
"""
