"""Stage ``train_model``: train NBV-Net / VoxNet / FC on the oracle shards.

    python -m nbv.stages.train experiment=quick model=voxnet
    python -m nbv.stages.train -m model=nbvnet,voxnet,fc train.lr=1e-3,1e-4     # one MLflow parent run
    python -m nbv.stages.train -m hparams_search=optuna model=nbvnet             # Optuna, maximises test acc

Inputs/outputs: ``io.index`` (default ``${paths.out}/dataset/index.json``) and ``io.out``
(default ``${paths.out}/train/<split>/<model>``), which receives ``best.pt``, ``last.pt``, ``metrics.json``,
``confusion.csv``/``confusion.png``. Every epoch logs train/test loss, top-1 and top-3 accuracy as
MLflow step metrics; the best-on-test model is logged with ``mlflow.pytorch.log_model`` (signature
and input example) and registered as ``nbv-<preset>-<model>``. Rerunning with ``last.pt`` present
resumes the same MLflow run from the next epoch and gives the curves an uninterrupted run gives:
the shuffling and dropout of epoch e depend only on (seed, e).
"""

from __future__ import annotations

from omegaconf import DictConfig

from ..app import hydra_app, watch_driver
from ..io import NBVError
from ..learn.fit import run_training

__all__ = ["main", "run_training"]


@hydra_app
def main(cfg: DictConfig) -> float:
    watch_driver()
    try:
        return run_training(cfg)
    except NBVError as e:
        raise SystemExit(f"error: {e}") from None


if __name__ == "__main__":
    main()
