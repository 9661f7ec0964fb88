"""DAgger rounds inside a training run (``train.dagger_at``, beyond the paper).

Algorithm 1 labels only the states on the oracle's own path, so a network trained on them is
asked, in evaluation, about states that its own choices reach and that path seldom visits (a low
side view next to the initial one, then another). After each epoch ``e`` of ``train.dagger_at``
the network being trained (its weight average with ``train.ema``) plans fixed-budget
reconstructions of every training instance (:func:`nbv.recon.oracle.policy_rollouts`) from
every initial view (or ``train.dagger_starts`` of them spread along the spiral). The states
after its first ``train.dagger_budget - 1`` views are labelled by the oracle exactly as the
shards are (label, every candidate's gain, overlap, keypoints, validity) and join the training
set from epoch ``e + 1`` on. The objects are the training split's alone (never the validation
or test ones); the test and validation sets do not change, so their curves stay comparable
across rounds.

Each round's examples are written as shards (``<out>/dagger/round<k>/<instance>.npz``, schema
``nbv-shard/2``, ``rollout = -k``) before the next epoch trains: an interrupted run reads them
back, and a run killed while a round is being labelled resumes from the epoch before it with the
same weights, so it labels the same states again. The render caches and surface samples come
from the dataset's preset folder (``<io.index>/../../renders/<instance>.npz`` and
``objects/<instance>/surface.npz``), or ``train.dagger_data``.
"""

from __future__ import annotations

import copy
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Mapping

import numpy as np

from ..io import NBVError, load_npz, read_json
from ..shards import dequantise, sidecar_path, write_shard

if TYPE_CHECKING:      # (the oracle's modules load Open3D: imported where they label)
    from ..recon.oracle import OracleParams

log = logging.getLogger("nbv.train")


def dagger_epochs(train: Mapping) -> list[int]:
    """``train.dagger_at`` (of the plain data of ``train``): the epochs after which a round is
    labelled (sorted, each in 1..epochs-1, so that some epoch trains on it); [] when null."""
    at = train.get("dagger_at")
    if at is None:
        return []
    at = [at] if isinstance(at, int) and not isinstance(at, bool) else list(at)
    epochs = int(train.get("epochs"))
    bad = [e for e in at if isinstance(e, bool) or not isinstance(e, int) or not 1 <= e < epochs]
    if bad or len(set(at)) != len(at):
        raise NBVError(f"train.dagger_at={at!r}: expected distinct epochs in 1..{epochs - 1} "
                       f"(train.epochs={epochs}: a round joins the training from the next epoch)")
    return sorted(at)


def dagger_budget(train: Mapping, max_iter: int) -> int:
    """``train.dagger_budget``: next-best views per rollout (2..oracle.max_iter)."""
    b = train.get("dagger_budget", 5)
    hi = int(max_iter)
    if isinstance(b, bool) or not isinstance(b, int) or not 2 <= b <= hi:
        raise NBVError(f"train.dagger_budget={b!r}: expected an integer in 2..{hi} "
                       "(oracle.max_iter)")
    return int(b)


def dagger_starts(train: Mapping) -> int | None:
    """``train.dagger_starts``: initial views per training instance that roll out (null: all)."""
    n = train.get("dagger_starts")
    if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
        raise NBVError(f"train.dagger_starts={n!r}: expected null (every initial view) or an "
                       "integer >= 1")
    return n


def data_folder(train: Mapping, index: Path) -> Path:
    """The preset folder holding ``renders/`` and ``objects/``: ``train.dagger_data``, else the
    dataset's (``<index>/../..``)."""
    given = train.get("dagger_data")
    return Path(given) if given else Path(index).resolve().parent.parent


@dataclass(frozen=True)
class DaggerSpec:
    """The DAgger rounds of a training run: after each epoch of ``epochs`` (``train.dagger_at``,
    :func:`dagger_epochs`; empty: none), ``budget`` next-best views from ``starts`` initial views
    of every training instance (:func:`dagger_starts`; None: all), whose render caches and
    surfaces lie under ``folder`` (:func:`data_folder`), labelled by the oracle under ``oracle``
    (with its ``reference``). With no round, the budget, starts and oracle are neither read nor
    checked (``oracle`` is None)."""

    epochs: tuple[int, ...] = ()
    budget: int = 5
    starts: int | None = None
    folder: Path | None = None
    oracle: OracleParams | None = None

    @classmethod
    def from_config(cls, train: Mapping, oracle: Mapping, index: Path) -> "DaggerSpec":
        """From the plain data of ``train`` and ``oracle`` and the dataset index's path; checked
        (the messages name the options)."""
        epochs = tuple(dagger_epochs(train))
        if not epochs:
            return cls()
        from ..recon.oracle import OracleParams

        budget = dagger_budget(train, oracle["max_iter"])
        starts = dagger_starts(train)
        return cls(epochs, budget, starts, data_folder(train, index),
                   OracleParams.from_config(oracle))


@dataclass(frozen=True)
class DaggerRound:
    """Round ``k`` (1, 2, ...) of a training run writing to ``out``, labelled after ``epoch``."""

    out: Path
    k: int
    epoch: int

    @property
    def folder(self) -> Path:
        return round_dir(self.out, self.k)


def start_rows(n_classes: int, n_views: int, n: int | None) -> list[int]:
    """The initial-view rows that roll out: all, or ``n`` spread evenly along the spiral (which
    is uniform over the hemisphere, so they are too)."""
    rows = np.arange(n_classes, n_views)
    if n is not None and n < len(rows):
        rows = rows[np.unique(np.linspace(0, len(rows) - 1, n).round().astype(int))]
    return rows.tolist()


def inputs_of(folder: Path, instance: str) -> tuple[Path, Path]:
    """(render cache, surface sample) of a training instance; a clear error when missing."""
    r, s = folder / "renders" / f"{instance}.npz", folder / "objects" / instance / "surface.npz"
    for p, what in ((r, "render cache"), (s, "surface sample")):
        if not p.is_file():
            raise NBVError(f"train.dagger_at: training instance {instance} has no {what} {p} "
                           "(set train.dagger_data to the preset folder holding renders/ and "
                           "objects/)")
    return r, s


def network_policy(model):
    """A batched fixed-budget policy of ``model`` (CPU, eval mode, a copy; through the CPU
    kernels' forward when they are on): uint8 grids (B, R, R, R) and visited classes -> each
    state's best-scoring unvisited class."""
    import torch

    from .. import kernels
    from ..planning.base import best_unvisited

    net = copy.deepcopy(model).to("cpu").float().eval()
    fast = kernels.accelerate(net)
    forward = fast or net
    mem = fast.memory_format if fast is not None else torch.contiguous_format

    def policy(grids: np.ndarray, visited: list[list[int]]) -> list[int]:
        out = []
        with torch.no_grad():
            for a in range(0, len(grids), 256):
                x = torch.from_numpy(dequantise(grids[a:a + 256]))[:, None]
                s = forward(x.contiguous(memory_format=mem)).double().numpy()
                out += [best_unvisited(si, v) for si, v in zip(s, visited[a:a + 256])]
        return out

    return policy


def label_instance(spec: DaggerSpec, policy, renders_p: Path, surface_p: Path, tag: int):
    """The policy's rollouts on one training instance labelled by the oracle: (grids, fields,
    visited, stats, coverage by step) as :func:`nbv.recon.label.shard_arrays` gives them."""
    from ..recon.label import shard_arrays
    from ..recon.oracle import policy_rollouts
    from ..recon.renders import load_renders
    from ..recon.truth import build_truth, view_cells

    p = spec.oracle
    r = load_renders(renders_p)
    W = load_npz(surface_p, what="surface sample")["points"]
    gt = build_truth(view_cells(r.view_points, r.n_views, p.leaf), W, r.n_classes, p)
    initial = start_rows(r.n_classes, r.n_views, spec.starts)
    res = policy_rollouts(gt.inputs(r.codes, r.spec), initial, p, policy, spec.budget, tag=tag)
    grids, fields, visited = shard_arrays(res, r.n_classes, r.initial_ids, p.max_iter)
    return grids, fields, visited, res.stats, res.coverage_by_iteration


def round_dir(out: Path, k: int) -> Path:
    return Path(out) / "dagger" / f"round{k}"


def written(p: Path) -> dict | None:
    """The sidecar of a round's shard when the shard was written whole (the sidecar is written
    after the ``.npz``, both atomically), else None; its checksum is verified when it is read."""
    side = sidecar_path(p)
    if not (p.is_file() and side.is_file()):
        return None
    try:
        return read_json(side, what="shard sidecar")
    except NBVError:
        return None


def round_shards(out: Path, k: int, instances: list[str]) -> list[Path] | None:
    """Round ``k``'s shards when every instance's was written, else None."""
    paths = [round_dir(out, k) / f"{o}.npz" for o in instances]
    return paths if all(written(p) is not None for p in paths) else None


def collect_round(spec: DaggerSpec, model, instances: list[str], rnd: DaggerRound,
                  progress: bool = False) -> tuple[list[Path], dict]:
    """Label round ``rnd`` on ``instances``; the shards already written (an interrupted round)
    are kept. Returns (shard paths, round statistics)."""
    from tqdm import tqdm

    k, epoch = rnd.k, rnd.epoch
    policy = network_policy(model)
    d = rnd.folder
    d.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    paths, n_ex, ended, cov = [], 0, 0, {}
    for o in tqdm(instances, desc=f"DAgger round {k}", unit="object", disable=not progress):
        p = d / f"{o}.npz"
        paths.append(p)
        side = written(p)
        if side is None:
            r_p, s_p = inputs_of(spec.folder, o)
            grids, fields, visited, stats, cov_it = label_instance(spec, policy, r_p, s_p, -k)
            side = write_shard(p, grids, fields, visited, {
                "object": o, "dagger_round": k, "after_epoch": epoch, "budget": spec.budget,
                "reference": spec.oracle.reference,
                "stats": {**stats, "coverage_by_step": {str(s): float(np.mean(v))
                                                        for s, v in sorted(cov_it.items())}}})
        n_ex += int(side["n_examples"])
        st = side.get("stats", {})
        ended += int(st.get("ended_no_candidate", 0))
        for s, v in st.get("coverage_by_step", {}).items():
            cov.setdefault(s, []).append(float(v))
    info = {"round": k, "after_epoch": epoch, "examples": n_ex, "instances": len(instances),
            "ended_no_candidate": ended, "seconds": round(time.perf_counter() - t0, 2),
            "train_coverage_by_step": {s: float(np.mean(v)) for s, v in sorted(cov.items())}}
    log.info("DAgger round %d (after epoch %d): %d examples from %d training instances, %.0f s",
             k, epoch, n_ex, len(instances), info["seconds"])
    return paths, info
