"""The trainer's geometry in torch and NumPy: projection, rotation conversions, rotation symmetries.

    camera        project: camera points -> pixels through K (torch)
    conversions   quaternion / 6D / rotation-matrix conversions (torch)
    symmetry      geodesic errors, a shape's rotation group, errors modulo it, the die's top face

Imports nothing else of train.
"""
