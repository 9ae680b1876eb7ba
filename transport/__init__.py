"""lumenpose transport over zenoh: wire codec, topics, processes, logs, the ``lumenpose`` CLI.

- :mod:`transport.codec`: the versioned binary wire format (schema in its docstring).
- :mod:`transport.topics`: key expressions; :mod:`transport.session`: zenoh configuration.
- :mod:`transport.nodes`: simulated publisher, fusion node, recorder, replay.
- :mod:`transport.logs`: MCAP writing/reading; :mod:`transport.smooth`: offline smoothing.
- :mod:`transport.demo`: ``lumenpose demo``; :mod:`transport.cli`: the command line.
"""
