# A user's folder of meshes (OBJ, PLY, STL, OFF; metres): every mesh file becomes an object.
# `objects.dir=/path/to/meshes` (Snakemake: --config meshes=DIR).
defaults:     # the types of these options: nbv/schema.py (Hydra checks them as it composes)
  - /schema/objects_dir@_here_
  - _self_
source: dir
dir: ???
train: []     # filled from the folder's file stems
test: []
scale: null        # null: the files are in metres | a factor (file units -> metres: 0.001 for mm,
                   # 0.0254 for inches) | auto: largest extent scaled to auto_extent (in info.json)
auto_extent: 0.166 # metres: the median largest extent of the paper's 14 training objects
