# SLURM through snakemake-executor-plugin-slurm 2.8 (in requirements.lock; or pip install -e '.[slurm]'):
#   snakemake --workflow-profile profiles/slurm reproduce_paper
# Cluster details live here; the rules only declare portable resources: threads (-> --cpus-per-task),
# mem_mb (-> --mem), runtime in minutes (-> -t) and gpu (-> --gpus, train_model only, from
# --config gpus_train=N). Every option below can be overridden on the command line, e.g.
#   --default-resources slurm_partition=short slurm_account=myproj   or   --jobs 10
# Tested for real on a one-node Debian slurm-wlm 22.05 cluster by tests/test_slurm.py (which adds
# fast status polling and `--slurm-status-command squeue`, as that test cluster has no accounting).
executor: slurm
jobs: 50                     # SLURM jobs queued/running at once (sites often cap submissions per user)
latency-wait: 60             # seconds to wait for outputs: NFS/Lustre show new files late
rerun-incomplete: true       # after a crash/kill: redo the jobs whose outputs were left incomplete
retries: 1                   # resubmit a failed job once (node failure, preemption)
# keep-going: true           # uncomment: a failing object does not stop the other objects' jobs
# SLURM status polling: defaults suit a busy cluster (first check after 40 s, then every 10 s).
# slurm-init-seconds-before-status-checks: 40
# seconds-between-status-checks: 10
# Without slurmdbd accounting `sacct` fails and jobs are never seen finishing: use squeue then.
# slurm-status-command: squeue
# Keep .snakemake/slurm_logs/<rule>/<jobid>.log of successful jobs too (failed ones are always kept).
# slurm-keep-successful-logs: true
default-resources:
  slurm_partition: "main"    # your partition (`sinfo -s`)
  # slurm_account: "myproj"  # where the site needs one (validated with sacctmgr; needs accounting)
  # slurm_extra: "'--qos=normal'"
  mem_mb: 2000               # only for rules that declare none (all nbv rules declare theirs)
  runtime: 30                # minutes, likewise
set-resources:
  train_model:
    slurm_partition: "main"  # e.g. "gpu": with --config gpus_train=1 the job asks for --gpus=1
    # gpu_model: "a100"      # -> --gpus=a100:N
# set-threads:
#   train_model: 8           # CPU threads for training (train.threads follows {threads})
