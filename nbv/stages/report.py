"""Stage ``build_report``: ``results/<preset>/REPORT.md`` from the evaluation folders.

    python -m nbv.stages.report experiment=quick io.out=results/quick/REPORT.md \
        'eval.inputs=[results/quick/eval/006_mustard_bottle,...]'

(default inputs: every folder of ``<out>/eval``; what it writes: :mod:`nbv.report`).
"""

from __future__ import annotations

from pathlib import Path

import hydra
from omegaconf import DictConfig

from .. import tracking
from ..app import clean_errors, need, to_dict
from ..report import build_report


def _default_inputs(cfg) -> list[Path]:
    d = Path(cfg.paths.out) / "eval"
    return sorted(p for p in d.iterdir() if (p / "summary.json").is_file()) if d.is_dir() else []


@clean_errors
def run(cfg: DictConfig) -> str:
    out = Path(need(cfg, "io.out"))
    inputs = [Path(p) for p in (cfg.eval.inputs or [])] or _default_inputs(cfg)
    with tracking.job_run("report", cfg.preset, to_dict(cfg), {}, enabled=cfg.tracking) as run_:
        text = build_report(cfg, inputs, out)
        if run_:
            run_.artifact(out)
            for f in sorted((out.parent / "report").glob("*")):
                run_.artifact(f, "report")
    return text


@hydra.main(version_base="1.3", config_path="../../conf", config_name="config")
def main(cfg: DictConfig) -> None:
    run(cfg)
    print(f"wrote {cfg.io.out}")


if __name__ == "__main__":
    main()
