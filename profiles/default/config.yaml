# Local runs: used by a bare `snakemake` in the repository (Snakemake picks up profiles/default
# next to the Snakefile, ./Snakefile); skip it with --workflow-profile none, or replace it
# with --workflow-profile profiles/slurm. Command-line options override these.
cores: all
rerun-incomplete: true
printshellcmds: false
keep-going: false
latency-wait: 5
