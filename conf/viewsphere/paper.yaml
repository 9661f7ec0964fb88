# Views on the upper hemisphere (z >= 0) of a sphere centred on the object, all looking at its centre.
defaults:     # the types of these options: nbv/schema.py (Hydra checks them as it composes)
  - /schema/viewsphere@_here_
  - _self_
radius: 0.4             # metres (the authors' code)
classes: even           # even: 14 equal-area spiral points on the upper hemisphere | authors: released 14
n_classes: 14
n_initial: 263          # initial views, uniform (equal-area spiral) over the upper hemisphere
min_clearance: 0.02     # metres between a view and the object surface; closer = collision
