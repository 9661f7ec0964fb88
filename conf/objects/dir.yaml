# A user's folder of meshes (OBJ, PLY, STL, OFF; metres): every mesh file becomes an object.
# `objects.dir=/path/to/meshes` (Snakemake: --config meshes=DIR).
source: dir
dir: ???
train: []     # filled from the folder's file stems
test: []
