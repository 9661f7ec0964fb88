# @package _global_
# Minutes on a laptop CPU: 12 training objects, 40 initial views, 320x240 (same field of view),
# one exploration rollout per initial view, NBV-Net on soft targets (docs/method.md: why).
defaults:
  - override /objects: ycb_quick
  - override /train: quick
preset: quick
viewsphere:
  n_initial: 40
oracle:
  explore: 1      # states off the oracle's path and past S_cov: a fixed budget asks the network
                  # there, and without them it repeats one view at >95 % coverage
sensor:
  width: 320
  height: 240
  fx: 262.5
  fy: 262.5
