# The quick preset's objects: twelve training objects and the same three held-out objects.
# Twelve distinct shapes (boxes, bottles, a mug and a cup, a pitcher, tools, a clamp, a banana, a
# toy plane) because what lets a network plan for an unseen object is the number of different
# shapes it learned from: with the same ~1,300 examples, 4 objects x 3 poses plan below `random`
# on the padlock while these 12 beat it on every held-out object (docs/method.md).
defaults:
  - ycb_paper
  - _self_
train:
  - 003_cracker_box
  - 004_sugar_box
  - 011_banana
  - 019_pitcher_base
  - 021_bleach_cleanser
  - 022_windex_bottle
  - 025_mug
  - 044_flat_screwdriver
  - 048_hammer
  - 051_large_clamp
  - 065-a_cups
  - 072-a_toy_airplane
