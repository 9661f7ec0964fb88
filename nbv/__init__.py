"""nbv: learning the next-best-view for 3D object reconstruction (NBV-Net and beyond).

Units are metres and radians throughout; "world" is the object's canonical frame (see
:mod:`nbv.mesh`), "camera" the OpenCV pinhole frame (x right, y down, z forward).
"""

__version__ = "0.1.0"
NUM_CLASSES = 14
