#!/usr/bin/env bash
# The main job: set up if needed, then run the default Snakemake target (the quick preset, meshes to
# results/quick/REPORT.md). Extra arguments go to snakemake, e.g. `bash scripts/run.sh reproduce_paper`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# reproduce_paper: its expected training time on this machine first (nbv/estimate.py)
.venv/bin/python -m nbv.estimate --cores "$(nproc)" "$@" || true
exec .venv/bin/snakemake --cores all "$@"
