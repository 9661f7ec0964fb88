"""Ctrl-C (docs/faults.md, "Faults"): after SIGINT to the Snakemake driver (``kill -INT`` of it
alone, or of its whole process group as a terminal's Ctrl-C) every job process is gone within
5 s and no MLflow run of the store stays RUNNING.

The mechanism on its own with a stand-in driver (fast), then through the real workflow: the
reduced DAG of one mesh up to a long VoxNet training (tests/dagutil.py), interrupted during
training."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from .dagutil import REPO, kill_group


def job_processes(driver: int) -> list[int]:
    """Live processes (no zombies) other than ``driver`` that inherited its NBV_DRIVER_PID: the
    jobs' shells, the jobs and their children, also any that lost their parent."""
    mark = f"NBV_DRIVER_PID={driver}".encode()
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == driver:
            continue
        try:
            if mark in (d / "environ").read_bytes().split(b"\0") and \
                    b"\nState:\tZ" not in (d / "status").read_bytes():
                out.append(int(d.name))
        except OSError:
            pass
    return out


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def wait_gone(driver: int, limit: float) -> tuple[float, list[int]]:
    """Seconds until no job process of ``driver`` remains (or ``limit``), and those left."""
    t0 = time.monotonic()
    while (left := job_processes(driver)) and time.monotonic() - t0 < limit:
        time.sleep(0.05)
    return time.monotonic() - t0, left


def interrupt(proc: subprocess.Popen, to: str) -> None:
    if to == "driver":
        os.kill(proc.pid, signal.SIGINT)         # kill -INT of the driver alone
    else:
        os.killpg(proc.pid, signal.SIGINT)       # Ctrl-C: the whole foreground process group


# a stand-in driver: passes SIGINT on (nbv.app.stop_jobs_on_interrupt) to a job that stops on it
# (nbv.app.exit_on_interrupt, under bash as Snakemake runs a job) and to one that ignores it
DRIVER = r"""
import os, signal, subprocess, sys, time
from nbv.app import driver_env, stop_jobs_on_interrupt
# a terminal's driver has Python's own SIGINT handler (a test run started in the background by a
# non-interactive shell inherits SIGINT ignored, which stop_jobs_on_interrupt leaves alone)
signal.signal(signal.SIGINT, signal.default_int_handler)
os.environ.update(driver_env())
assert stop_jobs_on_interrupt()
good = subprocess.Popen(["bash", "-c", "set -euo pipefail; " + sys.executable + " -c '"
    "import time; from nbv.app import watch_driver; assert watch_driver(); print(1, flush=True); "
    "time.sleep(600)' 2> " + sys.argv[1]], stdout=subprocess.PIPE)
stubborn = subprocess.Popen([sys.executable, "-c", "import signal, time; "
    "signal.signal(signal.SIGINT, signal.SIG_IGN); print(1, flush=True); time.sleep(600)"],
    stdout=subprocess.PIPE)
good.stdout.readline(), stubborn.stdout.readline()
try:                        # (a SIGINT can arrive as soon as "ready" is out)
    print("ready", flush=True)
    time.sleep(600)
except KeyboardInterrupt:
    t0 = time.monotonic()
    for p in (good, stubborn):
        print(p.wait(), round(time.monotonic() - t0, 2), flush=True)
"""


@pytest.mark.parametrize("to", ["driver", "group"])
def test_sigint_of_a_driver_reaches_its_jobs_and_sigkill_follows(tmp_path, to):
    """The driver passes SIGINT on to its processes: a job that stops on it is gone at once
    (killed by SIGINT, as a shell expects; a second SIGINT, the terminal's, changes nothing);
    one that ignores it gets SIGKILL 3 s later."""
    err = tmp_path / "job.err"
    proc = subprocess.Popen([sys.executable, "-c", DRIVER, str(err)], cwd=REPO,
                            stdout=subprocess.PIPE,
                            text=True, start_new_session=True,
                            env={k: v for k, v in os.environ.items() if k != "SLURM_JOB_ID"})
    try:
        assert proc.stdout.readline().strip() == "ready"
        assert len(job_processes(proc.pid)) == 3          # bash, its python, the stubborn one
        interrupt(proc, to)
        took, left = wait_gone(proc.pid, 10)
        assert not left and took < 5, (took, left)
        out, _ = proc.communicate(timeout=30)
        good, good_s, stubborn, stubborn_s = map(float, out.split())
        # bash, which got SIGINT too, ends by it as its python did; the stubborn job by SIGKILL
        assert good in (-signal.SIGINT, 128 + signal.SIGINT) and good_s < 2, out
        assert stubborn == -signal.SIGKILL and 2.5 < stubborn_s < 5, out
        assert err.read_text().strip() == "nbv: interrupted (SIGINT): stopping"
    finally:
        kill_group(proc)


def test_a_driver_that_dies_of_the_interrupt_still_kills_its_stubborn_job():
    """A driver that does not catch the KeyboardInterrupt (it dies of it at once) still sends
    SIGKILL to a job that ignores SIGINT: the deadline is not a daemon thread."""
    script = DRIVER.replace("try:", "if True:").replace("except KeyboardInterrupt:", "if False:")
    proc = subprocess.Popen([sys.executable, "-c", script, os.devnull], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True,
                            env={k: v for k, v in os.environ.items() if k != "SLURM_JOB_ID"})
    try:
        assert proc.stdout.readline().strip() == "ready"
        assert len(job_processes(proc.pid)) == 3
        os.kill(proc.pid, signal.SIGINT)
        took, left = wait_gone(proc.pid, 10)
        assert not left and took < 5, (took, left)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode != 0 and "KeyboardInterrupt" in err, err
    finally:
        kill_group(proc)


def _start_training(work: Path, epochs: int) -> tuple[subprocess.Popen, list[str]]:
    from .dagutil import start_training_dag

    return start_training_dag(work, epochs, 1, log=work / "snakemake.log")


@pytest.mark.slow      # ~30 s each; the default run keeps the stand-in driver test above
@pytest.mark.parametrize("to", ["driver", "group"])
def test_sigint_during_training_stops_every_job_and_ends_every_run(tmp_path, to):
    """SIGINT to Snakemake during training (~40 s): within 5 s no job process remains (the
    training, its shell, its background journal flush); Snakemake exits with an error, and no
    MLflow run of the store is RUNNING: the training's FAILED, the invocation's KILLED, the data
    jobs' journal records logged. ``group``: Ctrl-C of the whole process group (**slow**)."""
    import mlflow

    work = tmp_path / "w"
    proc, _ = _start_training(work, 400)
    try:
        assert any(b"nbv.stages.train" in _cmdline(p) for p in job_processes(proc.pid))
        interrupt(proc, to)
        took, left = wait_gone(proc.pid, 30)
        assert not left and took < 5, f"{len(left)} job process(es) left after {took:.1f} s"
        assert proc.wait(timeout=120) != 0
        text = (work / "snakemake.log").read_text()
        assert "nbv: interrupted" in text, text[-3000:]
        client = mlflow.MlflowClient(f"sqlite:///{work / 'results' / 'mlflow.db'}")
        runs = client.search_runs([e.experiment_id for e in client.search_experiments()])
        status = {r.info.run_name: r.info.status for r in runs}
        assert "RUNNING" not in status.values(), status
        assert status["train/voxnet/example"] in ("FAILED", "KILLED"), status
        assert [s for n, s in status.items() if n.startswith("workflow ")] == ["KILLED"], status
        assert {"prepare/box0", "render/box0", "label/box0"} <= set(status), status
        assert not list((work / "results" / ".mlflow-journal").glob("*.json"))
    finally:
        kill_group(proc)
        for p in job_processes(proc.pid):
            os.kill(p, signal.SIGKILL)
