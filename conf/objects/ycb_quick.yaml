# The quick preset's objects: twenty-four training objects and the same three held-out objects.
# Twenty-four distinct shapes (boxes, cans, bottles, a mug, cups, a pitcher, a bowl and a plate,
# fruit, tools, clamps, blocks, a toy plane) at 20 initial views each rather than twelve at 40:
# about the same number of examples (so the same training time), twice the shapes, and four
# validation objects instead of two to choose the checkpoint on. What lets a network plan for an
# unseen object is the number of different shapes it learned from (docs/method.md).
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
  - 002_master_chef_can
  - 008_pudding_box
  - 013_apple
  - 016_pear
  - 024_bowl
  - 029_plate
  - 033_spatula
  - 036_wood_block
  - 037_scissors
  - 042_adjustable_wrench
  - 061_foam_brick
  - 071_nine_hole_peg_test
