"""Core: geometry, rasterisation, silhouettes, colour, file primitives, the folder lock and
process lifecycle helpers every stage uses.

Nothing here imports another synthgen package.
"""
