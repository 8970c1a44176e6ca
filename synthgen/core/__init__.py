"""Core: geometry, rasterisation, silhouettes, colour and file primitives every stage uses.

Nothing here imports another synthgen package.
"""
