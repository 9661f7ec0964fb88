# Hydra multirun sweeps as SLURM jobs, through hydra-submitit-launcher 1.2 (in requirements.lock):
#   python -m nbv.stages.train -m hydra/launcher=slurm model=nbvnet,voxnet,fc io.index=results/paper/dataset/index.json
#   python -m nbv.stages.train -m hydra/launcher=slurm hparams_search=optuna ...      # Optuna trials as jobs
# Each sweep job is one SLURM job (a job array); the launcher waits for all of them and the sweep's
# MLflow runs are grouped under one parent as with the basic launcher. Site settings on the command
# line: hydra.launcher.partition=gpu hydra.launcher.account=myproj hydra.launcher.gpus_per_node=1
# Needs a shared file system for the repository, .venv/ and the sweep folder (jobs run the
# submitting Python). Submitit moves the job function and its return value as its own pickles in
# ${hydra.sweep.dir}/.submitit/ (job transport, written and read by us only; no data file).
# Tested on a one-node cluster by tests/test_slurm.py.
defaults:
  - submitit_slurm

partition: main          # `sinfo -s`
# account: myproj        # where the site needs one
timeout_min: 120         # wall-clock limit per job (minutes); the quick preset trains in minutes
cpus_per_task: 2         # set train.threads to the same value
mem_gb: 6                # FC (50 M parameters) needs ~1 GB plus the uint8 dataset
gpus_per_node: null      # e.g. 1 on a GPU partition: training picks CUDA when it is there
array_parallelism: 16    # sweep jobs running at once
setup: []                # shell lines run before the job, e.g. ["module load cuda/12.4"]
