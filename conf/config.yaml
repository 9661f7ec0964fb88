# Primary config shared by every nbv step (prepare, render, label, summarize, train, evaluate).
# Presets live in conf/experiment/ and override only what differs: `experiment=quick|paper`.
defaults:
  - _self_
  - objects: ycb_paper
  - sensor: kinect
  - viewsphere: paper
  - grid: default
  - oracle: paper
  - model: nbvnet
  - train: paper
  - eval: default
  - experiment: null
  - hparams_search: null   # e.g. hparams_search=optuna (with -m)
  - override hydra/job_logging: stdout
  - override hydra/hydra_logging: default

preset: paper          # name of the preset (results/<preset>/, MLflow experiment nbv-<preset>)
seed: 0
object: null           # the object a per-object job works on
tracking: true         # log this job to MLflow
kernels: null          # speed code of nbv/kernels: true | false | null (env NBV_KERNELS decides, on)

paths:
  results: ${oc.env:NBV_RESULTS,results}
  out: ${paths.results}/${preset}

# Inputs/outputs of the current job; the Snakemake rules pass them explicitly.
io:
  out: null        # output file or folder of the job
  mesh: null       # prepared mesh (render)
  renders: null    # render cache (label, evaluate)
  surface: null    # W_obj sample (label, evaluate)
  index: null      # dataset index.json (train, summarize)
  shards: null     # list of shard files (summarize)
  checkpoint: null # trained model (evaluate)
  screen: null     # screen.json of a user's folder of meshes (summarize names its refused meshes)
  metrics: null    # list of training metrics.json files (compare)

hydra:
  run:
    dir: .
  # a single run writes into the folders the workflow names (no .hydra/); each job of a sweep
  # gets its config snapshot (.hydra/config.yaml, hydra.yaml, overrides.yaml) in its own folder
  output_subdir: ${nbv.multirun_only:${hydra.mode},'.hydra'}
  sweep:
    dir: ${paths.out}/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}   # results/<preset>/multirun/...
    subdir: ${hydra.job.num}
  job:
    chdir: false
  callbacks:
    # one NBV_INVOCATION per multirun: jobs in processes of their own share one MLflow parent
    nbv_invocation:
      _target_: nbv.tracking.SweepInvocation
    # the sweep's folder, named on stderr at its start and end
    nbv_sweep_folder:
      _target_: nbv.app.SweepFolder
