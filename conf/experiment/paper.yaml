# @package _global_
# The paper's settings: 14 training objects x 263 initial views, 640x480, 500 epochs.
preset: paper
