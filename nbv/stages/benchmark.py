"""Stage ``benchmark_summary``: the out-of-distribution benchmark's tables, figure and report
section from the test objects' evaluation folders (what it computes: :mod:`nbv.benchmark`).

    python -m nbv.stages.benchmark experiment=quick io.out=results/quick/benchmark \
        'eval.inputs=[results/quick/benchmark/eval/pb_duck,...]'

The evaluation folders are those of ``benchmark_object`` jobs (``nbv.stages.evaluate`` on each
test object of :mod:`nbv.geometry.sources`, fixed budget).
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from .. import tracking
from ..app import clean_errors, hydra_app, need, to_dict
from ..benchmark import BASELINE, summarize
from ..io import NBVError


@clean_errors
def run(cfg: DictConfig) -> dict:
    out = Path(need(cfg, "io.out"))
    inputs = [Path(p) for p in (cfg.eval.inputs or [])]
    if not inputs:
        raise NBVError("benchmark: eval.inputs is empty (the test objects' evaluation folders)")
    with tracking.job_run("benchmark_summary", cfg.preset, to_dict(cfg), {},
                          enabled=cfg.tracking, journal=True) as run_:
        res = summarize(inputs, out, order=[str(p) for p in cfg.eval.planners])
        if run_:
            m = {}
            for p, rows in res["coverage"].items():
                for r in rows:
                    m[f"{p}.coverage_at_{r['views']}"] = r["mean"]
                    if "diff" in r:
                        m[f"{p}.diff_{BASELINE}_at_{r['views']}"] = r["diff"]
            run_.metrics({**m, "objects": res["n_objects"]})
            for f in sorted(out.glob("*")):
                if f.is_file():
                    run_.artifact(f, "benchmark")
    return res


@hydra_app
def main(cfg: DictConfig) -> None:
    res = run(cfg)
    print(f"benchmark: {res['n_objects']} objects, {len(res['planners'])} planners -> {cfg.io.out}")
    for p in res["planners"]:
        r3 = res["coverage"][p][min(3, res["budget"]) - 1]
        d = f"  Δ {r3['diff']:+.2f} [{r3['diff_low']:+.2f}, {r3['diff_high']:+.2f}]" \
            if "diff" in r3 else ""
        print(f"  {p:>15}: after {r3['views']} {r3['mean']:6.2f} % "
              f"[{r3['ci_low']:.2f}, {r3['ci_high']:.2f}]{d}")


if __name__ == "__main__":
    main()
