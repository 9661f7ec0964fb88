# ycb_pybullet_shapes: objects=ycb_pybullet with nbv's procedural shapes beside pybullet's random
# objects (`objects.shapes_train` of the train role of nbv.geometry.shapes: boxes, bricks, bins,
# frames, cylinders, cups, cones, prisms, rings, blocks, round shapes), and one development shape
# of each of the twelve families next to the six random development objects: labelled, never
# trained on, for train.val_objects (`objects=ycb_pybullet_shapes`, docs/evaluation.md).
defaults:
  - ycb_pybullet
  - _self_
shapes_train: 276  # every training shape of the first 300 (576: the later 300 too)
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
  # development objects (nbv.geometry.sources.roles()["dev"]): labelled, never trained on
  - rnd_051
  - rnd_256
  - rnd_424
  - rnd_543
  - rnd_712
  - rnd_919
  # development shapes (nbv.geometry.shapes.roles()["dev"], one per family): labelled, never trained on
  - shp_051
  - shp_053
  - shp_055
  - shp_060
  - shp_092
  - shp_110
  - shp_126
  - shp_143
  - shp_160
  - shp_193
  - shp_225
  - shp_226
