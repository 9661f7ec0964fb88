# Reconstruction of held-out objects (nbv.evaluate) and the report (nbv.report).
defaults:     # the types of these options: nbv/schema.py (Hydra checks them as it composes)
  - /schema/eval@_here_
  - _self_
planners:            # in this order in every table; networks come from `models` below
  - nbvnet
  - voxnet
  - fc
  - oracle            # ground-truth coverage gain under the paper's constraints (upper bound)
  - oracle_free       # the same without the overlap / keypoint constraints
  - lookahead_free_sum  # the teacher of objects=ycb_pybullet: the best 2-view continuation's summed
                      # coverage, without the constraints (docs/evaluation.md, "Planners")
  - random            # uniform among the unvisited classes, seeded by (seed, episode, visited)
  - unknown_voxels    # classic: unknown voxels seen (rays stop at occupied voxels)
  - entropy_ig        # classic: occlusion-aware entropy information gain (Isler et al. 2016)
models:              # network name -> checkpoint (best.pt) or MLflow model URI (runs:/..., models:/...)
  nbvnet: null       # a listed network left null is skipped with a warning; another network:
  voxnet: null       # +eval.models.NAME=PATH, or io.checkpoint=PATH (named after its model)
  fc: null
ensemble: mean       # a network given several checkpoints (train.dag_seeds, or A.pt+B.pt) plans
                     # with: mean (argmax of the mean log-softmax) | vote (the class most members
                     # rank first, their best unvisited one in the fixed budget; ties by the mean)
n_episodes: 10       # random initial poses per object (the same for every planner)
seed: 0              # initial poses: seeded by (seed, object name)
protocols: [paper, budget]
budget: 10           # fixed-budget protocol: exactly this many next-best views after the initial one
max_steps: 14        # paper protocol: at most this many next-best views (14 classes, no repeats)
reference: ${oracle.reference}   # observable | whole: W_obj that coverage is measured against
threads: 1           # torch / BLAS threads while planning (one grid at a time: 1 is fastest)
rays:
  side: 32           # rays per candidate: side x side pixel lattice over the grid's image box
  step: 0.33         # sample spacing along a ray, in voxels
classic_exclude_visited: true   # classic utilities score only unvisited candidates
ig_unknown_occupancy: 0.2       # entropy_ig: occupancy assumed for unknown voxels in the visibility
                                # product (0.5: the literal prior; see nbv/planning/utilities.py)
unknown_tol: 0.01    # |p - 0.5| <= tol: unknown; p > 0.5 + tol: occupied
save_grids: true     # store every step's grid (uint8 p*254) in grids.npz
progress: true       # tqdm bar over the episodes (planners x protocols x n_episodes)
meshes: null         # a folder of your own meshes: evaluate every mesh in it (see docs/evaluation.md)
inputs: null         # report: per-object evaluation folders (default: every folder of <out>/eval)
snapshot: {planner: null, episode: null, protocol: paper}   # report: Fig. 7 (null: the network
                                                            # with the longest reconstruction)
