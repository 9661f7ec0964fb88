"""The default run (issue §5) end to end on a fresh folder: its DAG time, where the time goes,
and its two learning criteria, beside this machine's own floors measured in the same run.

    bash scripts/setup.sh                         # first: the environment (not timed)
    .venv/bin/python benchmarks/quick_dag.py      # about five minutes on a 2-core CPU

Runs ``snakemake --cores N --config name=<name>`` (the default target, the quick preset) on an
empty ``results/<name>`` (removed first) and times it. Machines differ, so the DAG time is also
stated against two floors timed here before the DAG starts:

- the process floor: a bare ``python -c "import numpy"`` (what every job pays to start);
- the compute floor: one float32 GEMM of 1024 x 1024 matrices (2.1 GFLOP) in PyTorch on ``N``
  threads, the median of 20 (what the training and the rendering are made of).

Per stage it sums the job seconds of the rules' ``benchmark:`` files. The criteria, read from
the evaluation summaries: on every held-out object each network's mean coverage after 3
next-best views (fixed budget) is at least ``random``'s, and at most half of its first choices
go to one class. The table goes to ``benchmarks/results/quick_dag.md`` (:mod:`record`; ``--out``:
another folder). Snakemake's output is kept in ``results/<name>/snakemake.log``.

``--from DIR`` runs no DAG: it reports on a finished run's folder (its ``snakemake.log``, the
rules' ``benchmarks/`` files and ``eval/*/summary.json``; a run kept with ``--keep``, or the
stub folder of ``tests/test_benchmarks.py``), the floors measured as always.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import statistics
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from record import REPO, Log, add_out, wall  # noqa: E402

STAMP = re.compile(r"^\[(\w{3} \w{3} +\d+ \d\d:\d\d:\d\d \d{4})\]$")


def gemm_seconds(threads: int, n: int = 1024, runs: int = 20) -> float:
    """Median seconds of one n x n float32 matrix product on ``threads`` threads."""
    code = (f"import time, statistics, torch; torch.set_num_threads({threads}); "
            f"a = torch.randn({n}, {n}); b = torch.randn({n}, {n}); [a @ b for _ in range(3)]; "
            f"t = []\nfor _ in range({runs}):\n    t0 = time.perf_counter(); a @ b; "
            f"t.append(time.perf_counter() - t0)\nprint(statistics.median(t))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(p.stdout.strip())


def job_seconds(bench: Path) -> dict[str, float]:
    """Summed wall seconds of the rules' benchmark files, by stage (the folder under
    ``benchmarks/``, or the file's name for a one-job rule)."""
    out: dict[str, float] = {}
    for f in sorted(bench.rglob("*.tsv")):
        rel = f.relative_to(bench)
        stage = rel.parts[0] if len(rel.parts) > 1 else f.stem
        rows = f.read_text().strip().splitlines()
        out[stage] = out.get(stage, 0.0) + float(rows[-1].split("\t")[0])
    return out


def span_seconds(log: str) -> float:
    """Seconds from the first to the last job time stamp in Snakemake's output."""
    stamps = [datetime.strptime(m.group(1), "%a %b %d %H:%M:%S %Y")
              for m in map(STAMP.match, log.splitlines()) if m]
    if len(stamps) < 2:
        raise SystemExit("no job time stamps in Snakemake's output")
    return (stamps[-1] - stamps[0]).total_seconds()


def criteria(results: Path) -> dict:
    """Per held-out object: each network's coverage after 3 views, random's, and its top-class
    share of first choices (fixed budget)."""
    out = {}
    for d in sorted((results / "eval").iterdir()):
        f = d / "summary.json"
        if not f.is_file():
            continue
        pl = json.loads(f.read_text())["planners"]
        nets = {p: {"coverage_at_3": s["budget"]["coverage_at_3"],
                    "top_class_share": s["choices"]["budget"]["top_class_share"]}
                for p, s in pl.items() if "choices" in s}
        out[d.name] = {"random": pl["random"]["budget"]["coverage_at_3"], "networks": nets}
    if not out:
        raise SystemExit(f"{results}/eval: no evaluation summaries")
    return out


def run_dag(results: Path, name: str, cores: int) -> tuple[float, str]:
    """Build the default target into an empty ``results`` (``--config name=<name>``): the
    command's seconds and Snakemake's output (also kept in ``results/snakemake.log``)."""
    shutil.rmtree(results, ignore_errors=True)
    t0 = time.perf_counter()
    p = subprocess.run([str(REPO / ".venv" / "bin" / "snakemake"), "--cores", str(cores),
                        "--config", f"name={name}"], cwd=REPO, capture_output=True, text=True)
    total = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"snakemake failed:\n{p.stderr[-3000:]}")
    output = p.stdout + "\n" + p.stderr
    results.mkdir(parents=True, exist_ok=True)
    (results / "snakemake.log").write_text(output)
    return total, output


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--name", default="quick_dag", help="results/<name>: removed, then built")
    ap.add_argument("--cores", type=int, default=2)
    ap.add_argument("--target-s", type=float, default=300.0, help="the DAG time target")
    ap.add_argument("--keep", action="store_true", help="keep results/<name> afterwards")
    ap.add_argument("--from", dest="done", type=Path, default=None, metavar="DIR",
                    help="run nothing: report on the finished run's folder DIR")
    add_out(ap)
    a = ap.parse_args()
    if a.done is None and (not re.fullmatch(r"[A-Za-z0-9_.-]+", a.name) or a.name == "quick"):
        raise SystemExit(f"--name {a.name!r}: a plain folder name other than 'quick' (the "
                         "default run's own folder is not removed)")
    results = a.done or REPO / "results" / a.name
    log = Log()
    floor = statistics.median(wall([sys.executable, "-c", "import numpy"], 5))
    gemm = gemm_seconds(a.cores)
    gflops = 2 * 1024 ** 3 / gemm / 1e9
    log.say(f"process floor (python -c 'import numpy'): {floor:.2f} s; compute floor (1024^3 "
            f"float32 GEMM, {a.cores} threads): {1000 * gemm:.1f} ms = {gflops:.0f} GFLOP/s")
    if a.done is None:
        total, output = run_dag(results, a.name, a.cores)
    else:
        if not (results / "snakemake.log").is_file():
            raise SystemExit(f"{results}/snakemake.log: missing; --from needs a finished run's folder")
        total, output = None, (results / "snakemake.log").read_text()
    span = span_seconds(output)
    jobs = len(re.findall(r"^Finished job", output, flags=re.M))
    stages = job_seconds(results / "benchmarks")
    command = f"{total:.0f} s for the command" if total is not None else f"run in {results}"
    log.say(f"DAG: {jobs} jobs, {span:.0f} s from the first job to the last ({command}) = "
            f"{span / floor:.0f} x the process floor, {span / gemm:.0f} x the "
            f"compute floor; target {a.target_s:.0f} s: {'met' if span <= a.target_s else 'not met'}")
    log.say("job seconds by stage: " + ", ".join(f"{k} {v:.0f} s" for k, v in stages.items()))
    crit = criteria(results)
    ok = True
    for o, c in crit.items():
        for net, s in c["networks"].items():
            good = s["coverage_at_3"] >= c["random"] and s["top_class_share"] <= 0.5
            ok &= good
            log.say(f"{o}: {net} {s['coverage_at_3']:.2f} % after 3 views (random "
                    f"{c['random']:.2f} %), {100 * s['top_class_share']:.0f} % of first choices "
                    f"to one class: {'met' if good else 'not met'}")
    log.say(f"learning criteria: {'met' if ok else 'not met'} on every held-out object")
    figures = {"floor_s": floor, "gemm_s": gemm, "gflops": gflops, "cores": a.cores,
               "jobs": jobs, "span_s": span, "command_s": total, "stages_job_s": stages,
               "span_over_floor": span / floor, "span_over_gemm": span / gemm,
               "target_s": a.target_s, "time_met": span <= a.target_s, "criteria": crit,
               "criteria_met": ok}
    print(log.write("quick_dag", figures, a.out))
    if a.done is None and not a.keep:
        shutil.rmtree(results, ignore_errors=True)


if __name__ == "__main__":
    main()
