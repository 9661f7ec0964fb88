"""Write a benchmark's figures to ``benchmarks/results/<name>.md`` with date, commit and machine.

Every benchmark script prints as it goes and ends by calling :func:`write`, which replaces the
file with this run's figures: the text lines it printed and the JSON object of every figure.
Every script takes ``--out DIR`` (:func:`add_out`): the folder of its result file, by default
``benchmarks/results`` (the tests write into a temporary folder instead).
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
RESULTS = REPO / "benchmarks" / "results"


def add_out(ap) -> None:
    """The ``--out DIR`` option of every benchmark script: where its result file goes."""
    ap.add_argument("--out", type=Path, default=RESULTS,
                    help="folder of the result file (default: benchmarks/results)")


def machine() -> str:
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return f"{model}, {cores} usable cores, {platform.system()} {platform.release()}"


def commit() -> str:
    try:
        c = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                           text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                               capture_output=True, text=True).stdout.strip()
        return c + ("+uncommitted changes" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def write(name: str, lines: list[str], figures: dict, folder: Path | None = None) -> Path:
    """Replace ``<folder>/<name>.md`` (default folder: benchmarks/results) with these figures."""
    out = Path(folder or RESULTS) / f"{name}.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    cmd = " ".join([Path(sys.executable).name, *sys.argv])
    text = [f"# benchmarks/{name}.py", "", f"- date: {now}", f"- commit: {commit()}",
            f"- machine: {machine()}", f"- command: `{cmd}`", "", "```", *lines, "```", "",
            "All figures:", "", "```json", json.dumps(figures, indent=1, sort_keys=True), "```", ""]
    tmp = out.with_suffix(".md.tmp")
    tmp.write_text("\n".join(text))
    os.replace(tmp, out)
    return out


class Log:
    """Lines printed as a benchmark goes (``say``), kept for :func:`write`."""

    def __init__(self):
        self.lines: list[str] = []

    def say(self, text: str) -> None:
        print(text, flush=True)
        self.lines.extend(text.split("\n"))

    def write(self, name: str, figures: dict, folder: Path | None = None) -> Path:
        return write(name, self.lines, figures, folder)


def read(path: Path) -> dict:
    """The JSON figures block of a result file that :func:`write` wrote."""
    t = Path(path).read_text()
    return json.loads(t[t.index("```json") + len("```json"):t.rindex("```")])


def wall(cmd: list[str], runs: int, env: dict | None = None) -> list[float]:
    """Wall seconds of ``runs`` runs of ``cmd`` in the repository (with ``env`` added to the
    environment); a failing run ends the benchmark with its stderr."""
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True,
                           env={**os.environ, **(env or {})})
        out.append(time.perf_counter() - t0)
        if p.returncode != 0:
            raise SystemExit(f"{' '.join(cmd)} failed:\n{p.stderr[-2000:]}")
    return out


def run_logged(cmd: list[str], log: Path, threads: int = 1) -> None:
    """Run ``cmd`` in the repository with its output in ``log`` and ``OMP_NUM_THREADS=threads``;
    a failing run ends the benchmark, naming the log."""
    with open(log, "w") as f:
        p = subprocess.run(cmd, cwd=REPO, stdout=f, stderr=subprocess.STDOUT,
                           env={**os.environ, "OMP_NUM_THREADS": str(threads)})
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed, see {log}")
