# Helpers, paths and wildcard constraints shared by every rule. Logic lives in nbv: results
# folders and overrides in nbv.folders, the composed configs and what the DAG reads from them in
# nbv.workflow, processes and stale locks in nbv.processes.
import os
import time
import sys

from nbv import app, folders, journal, networks, processes, tracking
from nbv import workflow as nw
from nbv.geometry.mesh import NAME_PATTERN
from nbv.damage import DamageLedger

# Rules run `python`: the interpreter of the active software environment (a rule's conda env
# under --sdm conda). Without one, the driver's interpreter folder comes first on PATH, so a
# plain `.venv/bin/snakemake` runs the jobs with the venv's Python without activating it.
processes.use_driver_python()
# Results (and the embedded MLflow store) live under the working directory's results/.
os.environ.setdefault("NBV_RESULTS", os.path.abspath("results"))
# Jobs stop when this Snakemake process is gone (nbv.app.watch_driver).
os.environ.update(app.driver_env())
# Parsing this file reads only. What must act on files waits for the DAG build of a run (locks
# left by a killed run) or for onstart (damaged shards found while the DAG is built): see
# label_input_check below and nbv.damage.
DAMAGE = DamageLedger()
# One id per workflow invocation groups its MLflow runs (inherited by jobs, also on SLURM).
os.environ.setdefault(
    "NBV_INVOCATION", time.strftime("%Y%m%d-%H%M%S") + f"-{os.getpid()}"
)
# Every job but the training journals its run (no MLflow import, ~5 s each); onstart,
# onsuccess, onerror and a child process of the training log them (nbv.journal.flush_journal).
os.environ.setdefault(journal.JOURNAL_ENV, "1")
# The preset of the default target (quick, paper or custom-<meshes folder>); its results folder
# is folders.folder_of(DEFAULT, config): the preset, <preset>-<hash of the overrides> or name=.
# (`--config meshes=` arrives as None, like no meshes at all: the raw arguments tell them apart)
folders.check_config_args(workflow.config_settings.config_args or [])
DEFAULT = folders.default_preset(config)
folders.check_evaluate(config)              # evaluate= only with meshes=
if nw.user_form_message(config):          # a user's folder: what this form of the run does
    print(nw.user_form_message(config), file=sys.stderr)
if config.get("name"):
    folders.check_name(config["name"])
folders.say_folders(DEFAULT, config)   # where the overrides of this --config write (stderr only)
# The networks that the DAG trains and evaluates: names of conf/model/*.yaml (checked here).
if config.get("models") is not None:
    nw.check_models(config["models"])   # a bad list fails before any job


def models_of(preset):
    """The networks trained and evaluated in results/<preset>/ (nw.preset_models)."""
    return nw.preset_models(preset, config)


wildcard_constraints:
    preset=folders.PRESET_RE,
    object=NAME_PATTERN,  # letters and digits of any script, '.', '_', '-' (nbv.geometry.mesh)
    model=nw.model_re(),
    split=r"example|object",
    seed=r"[0-9]+",


def hydra_args_of(stage):
    """The Hydra overrides of a ``stage`` job (data | train | eval) of its results folder: the
    folder's, less --config hydra= overrides of groups the stage does not read
    (folders.hydra_overrides)."""
    return lambda wildcards: folders.quote(folders.hydra_overrides(wildcards.preset, config, stage))


def prepare_args(wildcards):
    """The data stage's overrides of a prepare job, and for a YCB test object of a user's folder
    (evaluate=trained) its source (nw.user_test_source)."""
    return folders.quote(folders.hydra_overrides(wildcards.preset, config, "data")
                         + nw.user_test_source(wildcards.preset, wildcards.object, config))


def config_of(stage):
    """A param that changes when the composed config a stage reads changes (nw.config_digest)."""
    return lambda wildcards: nw.config_digest(wildcards.preset, config, stage)


def object_arg(wildcards):
    """`object='NAME'` quoted for Hydra, so that names like `nan`, `true` or `1e3` stay strings
    (and escaped, folders.hydra_str: a name reaches the app as data)."""
    return folders.quote([f"object={folders.hydra_str(wildcards.object, quoted=True)}"])


def train_objects(preset):
    return nw.object_sets(preset, config)[0]


def test_objects(preset):
    return nw.object_sets(preset, config)[1]


def source_mesh(wildcards):
    at_dag_build()
    return nw.mesh_source(wildcards.preset, wildcards.object, config)


def screened_objects(preset):
    """The training objects of ``preset``: for a user's folder of meshes, those the
    screen_meshes checkpoint (of its data folder) accepted (the refused ones are named in the
    dataset summary)."""
    if folders.is_custom(preset, config):
        data = folders.data_folder(preset, config)
        return nw.accepted_objects(checkpoints.screen_meshes.get(preset=data).output[0])
    return train_objects(preset)


def data_of(preset):
    """The results folder whose data stages (objects/, renders/, shards/, dataset/) the training
    and evaluation of results/<preset>/ read: results/<preset>/ itself, or for a training-only
    override the folder it came from (folders.data_folder)."""
    return folders.data_folder(preset, config)


def dataset_index(wildcards):
    """The dataset index a training of results/<preset>/ reads (in its data folder, data_of)."""
    return f"results/{data_of(wildcards.preset)}/dataset/index.json"


def eval_object_inputs(wildcards):
    """The held-out object's mesh and surface sample (in the data folder, data_of)."""
    d = f"results/{data_of(wildcards.preset)}/objects/{wildcards.object}"
    return {"mesh": f"{d}/mesh.ply", "surface": f"{d}/surface.npz"}


def folder_meshes(wildcards):
    """The mesh files of a user's folder (inputs of screen_meshes)."""
    at_dag_build()
    return nw.folder_mesh_files(wildcards.preset, config)


def screen_input(wildcards):
    """screen.json for a user's folder of meshes (it names the refused meshes), else nothing."""
    if folders.is_custom(wildcards.preset, config):
        return checkpoints.screen_meshes.get(preset=wildcards.preset).output
    return []


def executing() -> bool:
    """Whether this invocation runs jobs (not a dry run, --summary, --report, --lint, ...)."""
    return (workflow.executor_plugin is not None and not workflow.dryrun and not workflow.touch
            and not workflow.remote_exec and not workflow.subprocess_exec)


def at_dag_build():
    """Once per invocation, from the input functions of the first jobs (screen_meshes,
    prepare_object, label_oracle): in a run (not a dry run), the locks left by a killed run are
    removed when no other Snakemake runs here (processes.clear_stale_locks), so that the same
    command resumes; Snakemake takes its lock only after the DAG is built."""
    if executing() and not getattr(workflow, "_nbv_locks_checked", False):
        workflow._nbv_locks_checked = True
        processes.clear_stale_locks()


def label_input_check(wildcards):
    """No input: while the DAG is built, the check of the shard that a label job would write.
    A damaged shard or sidecar (nbv.damage) is reported and its label job forced to rerun; the
    pair is moved aside at onstart, never deleted. Only the shards of the DAG's own folders are
    read."""
    at_dag_build()
    shard = f"results/{wildcards.preset}/shards/{wildcards.object}.npz"
    if not workflow.remote_exec and DAMAGE.check(shard) is not None:
        workflow.dag.forcefiles.add(shard)
    return []


def preset_shards(wildcards):
    shards = expand(
        "results/{preset}/shards/{object}.npz",
        preset=wildcards.preset,
        object=screened_objects(wildcards.preset),
    )
    return shards


def shards_arg(wildcards, input):
    """`io.shards=[...]`'s list of a dataset job's shards (dataset_index, dataset_summary)."""
    return "[" + ",".join(input.shards) + "]"


def metrics_arg(wildcards, input):
    """`io.metrics=[...]`'s list of the compare job's training metrics files."""
    return "[" + ",".join(input) + "]"


def screen_arg(wildcards, input):
    """`io.screen=` the screening of a user's folder of meshes, else nothing."""
    return f"io.screen={input.screen}" if input.screen else ""


def data_targets(preset):
    return [
        f"results/{preset}/dataset/index.json",
        f"results/{preset}/dataset/summary.md",
    ] + expand(
        "results/{preset}/objects/{object}/info.json",
        preset=preset,
        object=test_objects(preset),
    )


def targets(preset):
    """Every output of ``preset`` (quick, paper or custom-<dir>), in its folder of this config."""
    folder = folders.folder_of(preset, config)
    if folders.is_custom(folder, config):
        # a user's folder: its dataset; evaluate=shipped: the shipped network on its meshes
        # alone (user.smk); evaluate=trained: also the training and Table 1 (nbv.workflow)
        evaluate = folders.check_evaluate(config)
        if evaluate == "shipped":
            return [f"results/{folder}/shipped/REPORT.md"]
        out = data_targets(data_of(folder))
        if evaluate == "trained":
            out += [t.format(preset=folder) for t in train_targets() + eval_targets()]
        return out
    return data_targets(data_of(folder)) + [t.format(preset=folder)
                                            for t in train_targets() + eval_targets()]


def paper_targets(wildcards):
    """Inputs of `reproduce_paper`, computed only when it is requested."""
    return targets("paper")


# --- training (rules in train.smk) ---

def _train_runtime(wildcards):
    """Minutes of one training job (nbv/networks.py: per network and preset)."""
    return networks.train_minutes(wildcards.model, folders.preset_of(wildcards.preset, config))


def _train_mem(wildcards):
    return networks.train_mem_mb(wildcards.model)


def train_split_args(wildcards):
    """train.split=example, or train.split=object train.log_model=false (see nw.split_overrides)."""
    return " ".join(nw.split_overrides(wildcards.split))


def train_epochs_override(wildcards):
    """`--config epochs=N` shortens training without touching the data stages' parameters."""
    return f"train.epochs={config['epochs']}" if config.get("epochs") else ""


def dagger_inputs(wildcards):
    """The training objects' render caches and surface samples, which a training that labels
    DAgger rounds (train.dagger_at) reads; nothing otherwise."""
    if not nw.dagger_on(wildcards.preset, config):
        return []
    objs = screened_objects(wildcards.preset)
    data = data_of(wildcards.preset)
    return expand(
        "results/{preset}/renders/{object}.npz", preset=data, object=objs
    ) + expand(
        "results/{preset}/objects/{object}/surface.npz",
        preset=data,
        object=objs,
    )


def selection_inputs(wildcards):
    """The training objects' meshes and surface samples, which a training that chooses its
    checkpoint by its own episodes on the validation objects (train.select_metric=coverage) reads;
    nothing otherwise."""
    if not nw.coverage_selection(wildcards.preset, config):
        return []
    objs = screened_objects(wildcards.preset)
    return expand(
        "results/{preset}/objects/{object}/{f}",
        preset=data_of(wildcards.preset),
        object=objs,
        f=["mesh.ply", "surface.npz"],
    )


def train_runs(preset, split, model):
    """The training folders of ``model`` on ``split``: train/<split>/<model>/, or one
    train/<split>/<model>/seed<S>/ per seed of train.dag_seeds (nw.train_seeds)."""
    base = f"results/{preset}/train/{split}/{model}"
    seeds = nw.train_seeds(preset, config)
    return [f"{base}/seed{s}" for s in seeds] if seeds else [base]


def train_seed_arg(wildcards):
    """`train.seed=S` of a training of train.dag_seeds (the seed{S} folder's wildcard)."""
    return f"train.seed={wildcards.seed}"


def train_targets():
    """Comparison outputs, as templates over {preset} (see `targets` in common.smk)."""
    return [
        "results/{preset}/train/comparison.csv",
        "results/{preset}/train/comparison.md",
        "results/{preset}/train/curves.png",
    ]


def train_metrics(wildcards):
    """metrics.json of every network of the preset on every split of the preset's train.dag_splits
    (compare_models)."""
    return [
        f"{run}/metrics.json"
        for split in nw.train_splits(wildcards.preset, config)
        for model in models_of(wildcards.preset)
        for run in train_runs(wildcards.preset, split, model)
    ]


# --- evaluation (rules in evaluate.smk) ---


def _eval_checkpoints(preset):
    """{network: its example-split best.pt files} (one, or one per seed of train.dag_seeds)."""
    return {
        m: [f"{run}/best.pt" for run in train_runs(preset, "example", m)]
        for m in models_of(preset)
    }


def _eval_models(wildcards):
    return [p for ps in _eval_checkpoints(wildcards.preset).values() for p in ps]


def eval_model_args(wildcards, input):
    """`++eval.models.NAME=best.pt` for every network of the preset (with train.dag_seeds, the
    list of its seeds' best.pt: their ensemble plans), and `eval.planners` without the networks it
    does not train."""
    models = models_of(wildcards.preset)
    args = [
        f"++eval.models.{m}={ps[0]}" if len(ps) == 1 else f"++eval.models.{m}=[{','.join(ps)}]"
        for m, ps in _eval_checkpoints(wildcards.preset).items()
    ]
    return folders.quote(args + [nw.planners_override(wildcards.preset, config, models)])


def _eval_dirs(wildcards):
    return expand(
        "results/{preset}/eval/{object}/summary.json",
        preset=wildcards.preset,
        object=test_objects(wildcards.preset),
    )


def eval_dir_list(wildcards, input):
    """The evaluation folders of the job's summary.json inputs as one Hydra list."""
    return "[" + ",".join(os.path.dirname(p) for p in input.evals) + "]"


def eval_targets():
    """Report outputs, as templates over {preset} (hang them on `targets` in common.smk)."""
    return ["results/{preset}/REPORT.md"]


onstart:
    # Ctrl-C / kill -INT of this process: its jobs get SIGINT too, SIGKILL 3 s later, and onerror
    # ends the MLflow runs (nbv.app.stop_jobs_on_interrupt); SIGTERM keeps Snakemake's meaning
    app.stop_jobs_on_interrupt()
    DAMAGE.start()   # damaged shards found while the DAG was built: moved aside, then relabelled
    # (the invocation's targets name its MLflow parent run: "workflow all <id>")
    # (and the experiments it creates are those of the folders it writes: nw.target_folders)
    tracking.workflow_start(nw.targets_label(workflow.dag_settings),
                            nw.target_folders(workflow.dag_settings, DEFAULT, config))


onsuccess:
    tracking.workflow_end(True)
    # where the report landed and how to open the runs (nbv.workflow.finished_message)
    print(nw.finished_message(DEFAULT, config), file=sys.stderr)


onerror:
    tracking.workflow_end(False)
