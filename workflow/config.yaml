# Snakemake configuration (validated against workflow/schemas/config.schema.yaml).
# Override on the command line: snakemake --cores all --config meshes=DIR
preset: quick      # preset of the default target `all`: quick | paper (reproduce_paper is always paper)
meshes: null       # a folder of your own meshes (OBJ/PLY/STL/OFF, metres) -> results/custom-<folder>/
settings: quick    # the preset whose settings a folder of meshes runs with
objects: null      # optional list of object names replacing the preset's training objects
hydra: []          # extra Hydra overrides for every step, e.g. ["sensor.noise.base=0.0012"]
epochs: null       # training epochs, overriding the preset's (e.g. a shorter reproduce_paper)
threads_train: 2   # threads per training job
gpus_train: 0      # GPUs per training job (portable `gpu` resource; see workflow/profiles/)
