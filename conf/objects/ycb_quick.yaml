# A small set for the quick preset: four training objects and the same three held-out objects.
defaults:
  - ycb_paper
  - _self_
train:
  - 003_cracker_box
  - 021_bleach_cleanser
  - 025_mug
  - 048_hammer
