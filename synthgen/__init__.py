"""synthgen: synthetic data and domain randomization for 6D object pose estimation.

Importing the package does no work: renderers (bpy, mitsuba) load lazily inside the
backends that need them.
"""

__version__ = "0.1.0"
