# Software of every rule, used with `snakemake --sdm conda` (the default set-up is
# scripts/setup.sh's .venv; the rules then run its `python`, see common.smk). The environment is
# the project itself: pinned requirements.lock plus `pip install -e` of the repository.
# UNTESTED: conda is not installed on the machines this project is developed and tested on (their
# package registries serve PyPI and Debian only), so `--sdm conda` has never been run here.
# Note: Snakemake copies this file to .snakemake/conda/<hash>.yaml and conda resolves the pip
# paths below from there, so `../..` is the working directory: run `--sdm conda` from the
# repository root (the default) with the default --conda-prefix. Snakemake rebuilds the
# environment only when this file changes, not when requirements.lock does.
channels:
  - conda-forge
dependencies:
  - python=3.11
  - pip
  - pip:
      - -r ../../requirements.lock
      - -e ../..
