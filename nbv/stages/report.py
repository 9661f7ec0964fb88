"""Stage ``build_report``: ``results/<preset>/REPORT.md`` from the evaluation folders.

    python -m nbv.stages.report experiment=quick io.out=results/quick/REPORT.md \
        'eval.inputs=[results/quick/eval/006_mustard_bottle,...]'

(default inputs: every folder of ``<out>/eval``; what it writes: :mod:`nbv.report`).
"""

from __future__ import annotations

import re
from pathlib import Path

from omegaconf import DictConfig

from .. import tracking
from ..app import clean_errors, hydra_app, need, to_dict
from ..report import build_report


def _default_inputs(cfg) -> list[Path]:
    d = Path(cfg.paths.out) / "eval"
    return sorted(p for p in d.iterdir() if (p / "summary.json").is_file()) if d.is_dir() else []


@clean_errors
def run(cfg: DictConfig) -> str:
    out = Path(need(cfg, "io.out"))
    inputs = [Path(p) for p in (cfg.eval.inputs or [])] or _default_inputs(cfg)
    with tracking.job_run("report", cfg.preset, to_dict(cfg), {}, enabled=cfg.tracking,
                          journal=True) as run_:
        text = build_report(cfg, inputs, out)
        if run_:
            log_report(run_, out)
    return text


LINK_RE = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def linked_files(report: Path) -> list[Path]:
    """The local files REPORT.md links (images and tables), relative to its folder."""
    out = []
    for target in LINK_RE.findall(report.read_text()):
        if "://" in target or target.startswith("#"):
            continue
        p = Path(target)
        if not p.is_absolute() and ".." not in p.parts and (report.parent / p).is_file() \
                and p not in out:
            out.append(p)
    return out


def log_report(run_, out: Path) -> None:
    """REPORT.md, every file it links at the same relative path (so that its links resolve in
    the MLflow artifact view), and the tables and figures of ``report/``."""
    run_.artifact(out)
    linked = linked_files(out)
    for rel in linked:
        run_.artifact(out.parent / rel, str(rel.parent) if str(rel.parent) != "." else None)
    for f in sorted((out.parent / "report").glob("*")):
        if f.is_file() and Path("report") / f.name not in linked:
            run_.artifact(f, "report")


@hydra_app
def main(cfg: DictConfig) -> None:
    run(cfg)
    print(f"wrote {cfg.io.out}")


if __name__ == "__main__":
    main()
