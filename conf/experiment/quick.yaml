# @package _global_
# Minutes on a laptop CPU: 24 training objects, 20 initial views, 320x240 (same field of view),
# one exploration rollout per initial view, NBV-Net on soft targets (docs/method.md: why).
defaults:
  - override /objects: ycb_quick
  - override /train: quick
preset: quick
viewsphere:
  n_initial: 20   # per training object (24 of them: objects/ycb_quick.yaml)
oracle:
  explore: 1      # states off the oracle's path and past S_cov: a fixed budget asks the network
                  # there, and without them it repeats one view at >95 % coverage
model:            # 12 epochs of a few thousand examples: a network that must learn fast
  fc_init: glorot # TensorFlow's dense-layer default; PyTorch's shrinks the signal through the FC
                  # layers and leaves the network near its class prior for most of the 12 epochs
  dropout: 0.1    # 0.3 underfits at this length (12 objects: training top-1 0.31, 0.43 at 0.1)
sensor:
  width: 320
  height: 240
  fx: 262.5
  fy: 262.5
