# Snakemake configuration (validated against workflow/schemas/config.schema.yaml).
# Override on the command line: snakemake --config meshes=DIR (cores etc.: profiles/default)
preset: quick      # preset of the default target `all`: quick | paper (reproduce_paper is always paper)
meshes: null       # a folder of your own meshes (OBJ/PLY/STL/OFF, metres) -> results/custom-<folder>/
settings: quick    # the preset whose settings a folder of meshes runs with
evaluate: null     # a folder of meshes: null builds its dataset (renders, oracle labels) only;
                   # shipped: the shipped NBV-Net and every planner on its meshes, REPORT.md in
                   # results/custom-<folder>/shipped/ (no dataset, no training); trained: trains
                   # the networks on its meshes and evaluates them on the settings preset's
                   # held-out YCB objects, REPORT.md in results/custom-<folder>/
objects: null      # optional list of object names replacing the preset's training objects
hydra: []          # extra Hydra overrides for every step, e.g. ["sensor.noise.base=0.0012"]; with
                   # any, results go to results/<preset>-<8 hex of sha256 of the sorted overrides>/
name: null         # results/<name>/ (and MLflow experiment nbv-<name>) instead: [A-Za-z0-9_-]+,
                   # not quick/paper; it names the folder of `preset` (or of the meshes folder)
models: null       # networks trained and evaluated (conf/model/ names); null: the preset's
                   # train.dag_models (quick: nbvnet; paper: nbvnet, voxnet, fc); a list gives
                   # the run its own results folder (docs/layout.md, "Results folders")
epochs: null       # training epochs, overriding the preset's (e.g. a shorter reproduce_paper): its
                   # own results folder, and REPORT.md says that the training was shortened
threads_train: 2   # threads per training job
gpus_train: 0      # GPUs per training job (portable `gpu` resource; see profiles/)
