# SLURM through snakemake-executor-plugin-slurm (pip install -e '.[slurm]'):
#   snakemake --workflow-profile workflow/profiles/slurm reproduce_paper
# Cluster details live here; the rules only declare portable resources (threads, mem_mb, runtime, gpu).
executor: slurm
jobs: 50                     # jobs in the queue at once
latency-wait: 60             # shared file systems are slow to show new files
rerun-incomplete: true
retries: 1
default-resources:
  slurm_partition: "main"    # your partition (sinfo -s); set slurm_account too where the site needs one
  mem_mb: 2000
  runtime: 30                # minutes
set-resources:
  train_model:
    slurm_partition: "main"  # e.g. a GPU partition; request GPUs with --config gpus_train=1
