# nbv: meshes -> view-sphere renders -> oracle-labelled shards -> trained networks -> coverage
# evaluation. Default target: the quick preset end to end. `reproduce_paper`: the paper preset.
# The workflow's one entry: it only declares (config, schema, report, targets) and includes the
# rules of workflow/rules/; their logic lives in nbv (nbv.folders, nbv.workflow). A bare
# `snakemake` in the repository finds this file and its workflow profile profiles/default
# (Snakemake looks for profiles/default in the working directory and next to the Snakefile).
import os

from snakemake.utils import min_version, validate

min_version("9.0")


configfile: os.path.join(workflow.basedir, "workflow", "config.yaml")


validate(config, "workflow/schemas/config.schema.yaml")


report: "workflow/report/workflow.rst"


include: "workflow/rules/common.smk"
include: "workflow/rules/data.smk"
include: "workflow/rules/train.smk"
include: "workflow/rules/evaluate.smk"
include: "workflow/rules/benchmark.smk"
include: "workflow/rules/user.smk"


rule all:
    default_target: True
    input:
        targets(DEFAULT),


rule reproduce_paper:
    input:
        paper_targets,
