# Software of every rule (used with `snakemake --sdm conda`); the default set-up is scripts/setup.sh.
channels:
  - conda-forge
dependencies:
  - python=3.11
  - pip
  - pip:
      - -r ../../requirements.lock
      - -e ../..
