# Local runs: `snakemake --workflow-profile workflow/profiles/default` (or --profile).
cores: all
rerun-incomplete: true
printshellcmds: false
keep-going: false
latency-wait: 5
