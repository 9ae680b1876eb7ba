"""lumenpose transport over zenoh (message codec, publishers, fusion node).

Not yet built: see the open zenoh-pipeline issue. Nothing here pretends to work.
"""
