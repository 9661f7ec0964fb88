# Helpers, paths and wildcard constraints shared by every rule. Logic lives in nbv.workflow.
import os
import sys
import time

from nbv import tracking
from nbv import workflow as nw

PY = sys.executable
# Results (and the embedded MLflow store) live under the working directory's results/.
os.environ.setdefault("NBV_RESULTS", os.path.abspath("results"))
# One id per workflow invocation groups its MLflow runs (inherited by jobs, also on SLURM).
os.environ.setdefault(
    "NBV_INVOCATION", time.strftime("%Y%m%d-%H%M%S") + f"-{os.getpid()}"
)
DEFAULT = nw.custom_name(config["meshes"]) if config.get("meshes") else config["preset"]


wildcard_constraints:
    preset=nw.PRESET_RE,
    object=r"[A-Za-z0-9][A-Za-z0-9._-]*",
    model=r"nbvnet|nbvnet_stride2|voxnet|fc",


def hydra_args(wildcards):
    """Hydra overrides of a job's preset (quick, paper or a user's folder of meshes)."""
    return nw.quote(nw.hydra_overrides(wildcards.preset, config))


def object_arg(wildcards):
    """`object='NAME'` quoted for Hydra, so that names like `nan`, `true` or `1e3` stay strings."""
    return nw.quote([f"object='{wildcards.object}'"])


def train_objects(preset):
    return nw.object_sets(preset, config)[0]


def test_objects(preset):
    return nw.object_sets(preset, config)[1]


def source_mesh(wildcards):
    return nw.mesh_source(wildcards.preset, wildcards.object, config)


def preset_shards(wildcards):
    return expand(
        "results/{preset}/shards/{object}.npz",
        preset=wildcards.preset,
        object=train_objects(wildcards.preset),
    )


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
    out = data_targets(preset)
    if not preset.startswith("custom-"):
        out += [t.format(preset=preset) for t in train_targets() + eval_targets()]
    return out


# --- training (rules in train.smk) ---
TRAIN_MODELS = ["nbvnet", "voxnet", "fc"]

# Minutes per training job (500 epochs on 2 CPU threads for `paper`; a few epochs for `quick`).
_TRAIN_RUNTIME = {
    "paper": {"nbvnet": 900, "nbvnet_stride2": 240, "voxnet": 600, "fc": 600},
    "quick": {"nbvnet": 30, "nbvnet_stride2": 15, "voxnet": 20, "fc": 20},
}


def _train_runtime(wildcards):
    table = _TRAIN_RUNTIME.get(wildcards.preset, _TRAIN_RUNTIME["paper"])
    return table[wildcards.model]


def _train_mem(wildcards):
    # FC: 50 M parameters + Adam moments + gradients ~0.8 GB, plus the uint8 dataset.
    return 6000 if wildcards.model == "fc" else 4000


def train_epochs_override(wildcards):
    """`--config epochs=N` shortens training without touching the data stages' parameters."""
    return f"train.epochs={config['epochs']}" if config.get("epochs") else ""


def train_targets():
    """Comparison outputs, as templates over {preset} (see `targets` in common.smk)."""
    return [
        "results/{preset}/train/comparison.csv",
        "results/{preset}/train/comparison.md",
        "results/{preset}/train/curves.png",
    ]


# --- evaluation (rules in evaluate.smk) ---
EVAL_MODELS = ["nbvnet", "voxnet", "fc"]


def _eval_models(wildcards):
    return expand(
        "results/{preset}/train/{model}/best.pt", preset=wildcards.preset, model=EVAL_MODELS
    )


def _eval_dirs(wildcards):
    return expand(
        "results/{preset}/eval/{object}/summary.json",
        preset=wildcards.preset,
        object=test_objects(wildcards.preset),
    )


def eval_targets():
    """Report outputs, as templates over {preset} (hang them on `targets` in common.smk)."""
    return ["results/{preset}/REPORT.md"]


onstart:
    tracking.workflow_start()


onsuccess:
    tracking.workflow_end(True)


onerror:
    tracking.workflow_end(False)
