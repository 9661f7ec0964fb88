# nbv: meshes -> view-sphere renders -> oracle-labelled shards -> trained networks -> coverage
# evaluation. Default target: the quick preset end to end. `reproduce_paper`: the paper preset.
import os

from snakemake.utils import min_version, validate

min_version("9.0")


configfile: os.path.join(workflow.basedir, "workflow", "config.yaml")


validate(config, "workflow/schemas/config.schema.yaml")


include: "workflow/rules/common.smk"
include: "workflow/rules/data.smk"
include: "workflow/rules/train.smk"
include: "workflow/rules/evaluate.smk"


rule all:
    default_target: True
    input:
        targets(DEFAULT),


rule reproduce_paper:
    input:
        targets("paper"),
