# Pinhole depth camera, Kinect-v1-like: 640x480, fx = fy = 525 px (62.7 deg x 49.1 deg field of view).
defaults:     # the types of these options: nbv/schema.py (Hydra checks them as it composes)
  - /schema/sensor@_here_
  - _self_
width: 640
height: 480
fx: 525.0
fy: 525.0
cx: null          # principal point (px); null = (width - 1) / 2
cy: null          # null = (height - 1) / 2
near: 0.05        # metres; hits closer than this are dropped
far: 3.5          # metres; hits beyond are dropped
noise:
  # Axial noise sigma(z) = base + quad * (z - 0.4)^2 metres (Nguyen et al. 2012 for Kinect v1 use
  # base 0.0012, quad 0.0019). Off by default so that labels are noise-free; seeded per view.
  base: 0.0
  quad: 0.0
