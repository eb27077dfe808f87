"""scand: plans and drives the rotary table (the redundant 7th axis) of a robotic
laser-scanning cell.

Units at every interface are millimetres, degrees and seconds; inside the code angles are
radians.
"""

__version__ = "0.1.0"
