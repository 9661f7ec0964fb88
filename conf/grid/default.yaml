# Probabilistic occupancy grid over a cube centred on the object.
defaults:     # the types of these options: nbv/schema.py (Hydra checks them as it composes)
  - /schema/grid@_here_
  - _self_
resolution: 32
margin: 0.05            # fraction of the object's largest extent added on every side of the cube
p_hit: 0.7
p_miss: 0.4
p_min: 0.12
p_max: 0.97
