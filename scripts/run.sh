#!/usr/bin/env bash
# The main job: set up if needed, then run the default Snakemake target (the quick preset, meshes to
# results/quick/REPORT.md). Extra arguments go to snakemake, e.g. `bash scripts/run.sh reproduce_paper`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/snakemake --cores all "$@"
