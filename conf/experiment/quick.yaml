# @package _global_
# Minutes on a laptop CPU: 4 training objects, 40 initial views, 320x240 (same field of view).
defaults:
  - override /objects: ycb_quick
  - override /train: quick
preset: quick
viewsphere:
  n_initial: 40
sensor:
  width: 320
  height: 240
  fx: 262.5
  fy: 262.5
