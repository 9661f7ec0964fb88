"""MLflow tracking shared by every step: one run per job, grouped per workflow invocation.

* Grouping: the workflow's ``onstart`` creates the experiment and a parent run once, and exports
  ``NBV_PARENT_RUN_ID`` / ``NBV_INVOCATION``; every job's run is a child of it (tag
  ``mlflow.parentRunId``) and carries the tag ``nbv.invocation``.
* A job's run (:func:`job_run`) logs the part of the config its stage reads, its metrics and
  ``job_seconds``; under Snakemake the small jobs journal theirs instead (:mod:`nbv.journal`: no
  MLflow import), logged by the next tracked job, a child process of the training and the
  invocation's end.
* The store, retries, experiments and parent runs: :mod:`nbv.mlflow_store`.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time
from typing import Any, Callable, Iterator

from .io import NBVError
from .journal import JournalRun, flush_journal, journal_active, journal_dir, open_record
from .mlflow_store import (check_tracking, ensure_experiment, experiment_name, file_ref_tags,
                           git_commit, invocation_parent, open_store, retry, safe_params,
                           tracking_enabled)

# the config groups each stage reads: its run logs only these as params (the whole composed
# config is 100+ keys, most of them another stage's)
STAGE_GROUPS = {
    "prepare": ("objects", "oracle"),
    "screen": ("objects", "viewsphere"),
    "render": ("sensor", "viewsphere"),
    "label": ("sensor", "viewsphere", "grid", "oracle"),
    "dataset_summary": ("viewsphere", "grid", "oracle"),
    "evaluate": ("sensor", "viewsphere", "grid", "oracle", "eval"),
    "report": ("eval",),
}


def stage_params(stage: str, cfg: dict[str, Any]) -> dict[str, Any]:
    """The part of a job's composed config (a plain dict) that ``stage`` reads, with the seed
    and the job's object; a stage not in :data:`STAGE_GROUPS` gets ``cfg`` unchanged."""
    groups = STAGE_GROUPS.get(stage)
    if groups is None:
        return cfg
    out = {k: cfg[k] for k in ("seed", "object") if cfg.get(k) is not None}
    out.update({g: cfg[g] for g in groups if g in cfg})
    # user overrides outside the known groups (e.g. ``+db.password=...``) are still logged
    known = set(groups) | {"seed", "object", "io", "paths", "hydra", "preset", "tracking",
                           "kernels", "objects", "sensor", "viewsphere", "grid", "oracle",
                           "model", "train", "eval", "hparams_search"}
    out.update({k: v for k, v in cfg.items() if k not in known})
    return out


def scheduler_tags() -> dict[str, str]:
    """Where the job ran: host and process (pid and its start time, so that a later invocation
    can tell a run whose process was killed), and the SLURM job (id, cluster, partition)."""
    import socket

    from .app import process_start

    tags = {"nbv.host": socket.gethostname(), "nbv.pid": str(os.getpid()),
            "nbv.pid_start": process_start(os.getpid()) or ""}
    for env, tag in (("SLURM_JOB_ID", "nbv.slurm.job_id"), ("SLURM_CLUSTER_NAME", "nbv.slurm.cluster"),
                     ("SLURM_JOB_PARTITION", "nbv.slurm.partition")):
        if os.environ.get(env):
            tags[tag] = os.environ[env]
    return tags


def start_parent(preset: str, targets: str) -> tuple[str, str]:
    """Create the experiment and the invocation's parent run; return (run_id, invocation id).

    An invocation id shared by several processes (``NBV_INVOCATION``: a sweep's jobs started by
    submitit, SLURM jobs) gets one parent for all of them, found or created under a lock.
    """
    check_tracking()
    open_store()
    exp = ensure_experiment(experiment_name(preset))
    inv = os.environ.get("NBV_INVOCATION") or time.strftime("%Y%m%d-%H%M%S") + f"-{os.getpid()}"
    return invocation_parent(exp, inv, preset, targets), inv


def end_parent(run_id: str, ok: bool) -> None:
    from mlflow.tracking import MlflowClient

    open_store()
    retry(lambda: MlflowClient().set_terminated(run_id, "FINISHED" if ok else "FAILED"))


def workflow_start(targets: str | None = None, folders: list[str] | tuple[str, ...] = ()) -> str | None:
    """Snakemake ``onstart``: fail fast on an unreachable or unreadable store, create the store
    and the experiments of the results ``folders`` the invocation writes
    (:func:`nbv.workflow.target_folders`) once, so that its parallel jobs do not race on them,
    and no other (a quick run made an empty ``nbv-paper`` when both were made here), mark the runs
    of killed processes KILLED; return the invocation id (None with tracking off: nothing is
    opened). A job of another folder creates its experiment itself (:func:`ensure_experiment`
    copes with a concurrent creation)."""
    if targets:
        os.environ["NBV_TARGETS"] = targets      # jobs started from here on inherit it
    if not tracking_enabled():
        return None
    check_tracking()
    open_store()
    for f in folders:
        ensure_experiment(experiment_name(f))
    mark_killed_runs()
    flush_journal()               # records a killed invocation left behind (KILLED when their job is)
    return os.environ["NBV_INVOCATION"]


def mark_killed_runs() -> list[str]:
    """Runs of this host still RUNNING whose process (tags ``nbv.pid``, ``nbv.pid_start``) is
    gone: a job or a Snakemake killed with ``kill -9`` never closed them. Ended as KILLED; returns
    their ids. (Runs of other hosts are left alone: their processes cannot be seen from here.)"""
    import socket

    from mlflow.tracking import MlflowClient

    from .app import process_alive

    open_store()
    client = MlflowClient()
    exps = [e.experiment_id for e in retry(lambda: client.search_experiments())
            if e.name.startswith("nbv-")]
    if not exps:
        return []
    host = socket.gethostname()
    flt = f"attributes.status = 'RUNNING' and tags.`nbv.host` = '{host}'"
    killed = []
    for r in retry(lambda: client.search_runs(exps, filter_string=flt, max_results=5000)):
        pid = r.data.tags.get("nbv.pid")
        if not pid or not pid.isdigit():
            continue
        if not process_alive(int(pid), r.data.tags.get("nbv.pid_start") or None):
            retry(lambda: client.set_terminated(r.info.run_id, "KILLED"))
            killed.append(r.info.run_id)
    if killed:
        print(f"nbv: {len(killed)} MLflow run(s) of killed processes marked KILLED",
              file=sys.stderr)
    return killed


def workflow_end(ok: bool) -> None:
    """Snakemake ``onsuccess``/``onerror``: close the invocation's parent runs (KILLED after a
    Ctrl-C, :func:`nbv.app.interrupted`). After a failure, also the runs of jobs that ended
    without closing theirs (SIGKILL, :func:`mark_killed_runs`): Snakemake has waited for every
    job by then, so none stays RUNNING."""
    from .app import interrupted

    inv = os.environ.get("NBV_INVOCATION")
    if not inv or os.environ.get("NBV_TRACKING", "on").lower() in ("off", "0", "false"):
        return
    open_store()
    from mlflow.tracking import MlflowClient

    flush_journal()               # the invocation's journalled jobs, before its parent closes
    if not ok:
        mark_killed_runs()
    client = MlflowClient()
    exps = [e.experiment_id for e in retry(lambda: client.search_experiments())
            if e.name.startswith("nbv-")]
    if not exps:
        return
    status = "FINISHED" if ok else "KILLED" if interrupted() else "FAILED"
    flt = f"tags.`nbv.invocation` = '{inv}' and tags.`nbv.rule` = 'workflow'"
    for r in retry(lambda: client.search_runs(exps, filter_string=flt)):
        retry(lambda: client.set_terminated(r.info.run_id, status))
    if ok:
        from .learn.registry import refresh_descriptions

        try:              # the registered models' descriptions gain the benchmark's figures
            refresh_descriptions()
        except Exception as e:  # the runs are logged; a description is not worth failing for
            print(f"warning: the registered models' descriptions were not updated ({e})",
                  file=sys.stderr)


@contextlib.contextmanager
def _journal_run(stage: str, preset: str, cfg: dict[str, Any] | None, tags: dict[str, str],
                 name: str) -> Iterator[JournalRun]:
    r = open_record(stage, preset, tags, name)   # from here on a killed job is logged as KILLED
    with _job_body(r, stage, cfg, r.close):
        yield r


@contextlib.contextmanager
def _job_body(r, stage: str, cfg: dict[str, Any] | None, close: Callable[[bool], None]):
    """A job's params, its body, its ``job_seconds``, then ``close(ok)`` whatever happened."""
    t0 = time.perf_counter()
    ok = False
    try:
        if cfg:
            r.params(stage_params(stage, cfg))
        yield
        ok = True
    finally:
        try:
            r.metrics({"job_seconds": time.perf_counter() - t0})
        finally:
            close(ok)


class Run:
    """Thin wrapper over an active MLflow run with retried logging calls."""

    def __init__(self, mlflow, run):
        self.mlflow, self.run = mlflow, run
        self.run_id = run.info.run_id

    def params(self, params: dict[str, Any]) -> None:
        items = list(safe_params(params).items())
        for i in range(0, len(items), 90):
            chunk = dict(items[i:i + 90])
            retry(lambda: self.mlflow.log_params(chunk))

    def metrics(self, metrics: dict[str, float], step: int | None = None) -> None:
        m = {k: float(v) for k, v in metrics.items() if v is not None}
        retry(lambda: self.mlflow.log_metrics(m, step=step))

    def tags(self, tags: dict[str, Any]) -> None:
        t = {k: str(v) for k, v in tags.items()}
        retry(lambda: self.mlflow.set_tags(t))

    def artifact(self, path: str | os.PathLike, subdir: str | None = None) -> None:
        retry(lambda: self.mlflow.log_artifact(str(path), artifact_path=subdir))

    def file_ref(self, key: str, path: str | os.PathLike) -> None:
        """Record a large output by path, size and checksum instead of copying it."""
        self.tags(file_ref_tags(key, path))


@contextlib.contextmanager
def job_run(stage: str, preset: str, cfg: dict[str, Any] | None = None,
            wildcards: dict[str, str] | None = None, run_name: str | None = None,
            enabled: bool = True, journal: bool = False,
            flush: bool | str = True) -> Iterator[Run | JournalRun | None]:
    """Open the MLflow run of one job (child of the invocation's parent when there is one).

    Disabled (``enabled=False`` or ``NBV_TRACKING=off``) it yields ``None`` and logs nothing.
    With ``journal`` and a workflow's journal on (:func:`journal_active`) the run is written as a
    record that a later :func:`flush_journal` logs; otherwise the run opens now, after logging
    the records other jobs left (with ``flush``, unless another process is logging them).
    ``flush="background"`` (the training) logs them in a child process instead, beside the
    job's own work, and waits for it when the job ends: the records of the data stages reach
    MLflow while the network trains, and nothing is logged in the jobs after it. (Beyond
    ``stage`` and ``preset``, the parameters are keyword options with defaults, named at every
    call site.)
    """
    if not enabled or os.environ.get("NBV_TRACKING", "on").lower() in ("off", "0", "false"):
        yield None
        return
    tags = {"nbv.rule": stage, "nbv.preset": preset, "nbv.git_commit": git_commit(),
            "nbv.invocation": os.environ.get("NBV_INVOCATION", "interactive")}
    for k, v in (wildcards or {}).items():
        tags[f"nbv.wildcard.{k}"] = v
    tags.update(scheduler_tags())
    name = run_name or "/".join([stage, *(wildcards or {}).values()])
    if journal and journal_active():
        with _journal_run(stage, preset, cfg, tags, name) as jr:
            yield jr
        return
    check_tracking()
    mlflow = open_store()
    flusher = None
    if flush == "background" and journal_active():
        flusher = flush_journal_in_background()
    elif flush and journal_active():
        flush_journal(block=False)
    exp = ensure_experiment(experiment_name(preset))
    parent = os.environ.get("NBV_PARENT_RUN_ID")
    if not parent and os.environ.get("NBV_INVOCATION"):
        parent = invocation_parent(exp, os.environ["NBV_INVOCATION"], preset)
    if parent:
        tags["mlflow.parentRunId"] = parent
    run = retry(lambda: mlflow.start_run(experiment_id=exp, run_name=name, tags=tags))
    r = Run(mlflow, run)
    try:
        with _job_body(r, stage, cfg, lambda ok: retry(lambda: mlflow.end_run("FINISHED" if ok else "FAILED"))):
            yield r
    finally:
        if flusher is not None:
            wait_flusher(flusher)


def flush_journal_in_background() -> subprocess.Popen | None:
    """Start ``python -m nbv.tracking flush --no-wait --nice 10`` (:func:`flush_journal`, not
    waiting for another flush, at a lower CPU priority); None when there is nothing to log."""
    d = journal_dir()
    if not d.is_dir() or not any(d.glob("*.json")):
        return None
    try:
        return subprocess.Popen([sys.executable, "-m", "nbv.tracking", "flush", "--no-wait",
                                 "--nice", "10"], stdin=subprocess.DEVNULL)
    except OSError as e:
        print(f"warning: the journal's records are left to a later flush ({e})", file=sys.stderr)
        return None


def wait_flusher(p: subprocess.Popen) -> None:
    """Wait for a background flush; a failed one only warns (its records stay in the journal
    for the next flush: the workflow's end logs them)."""
    if p.wait() != 0:
        print(f"warning: the background journal flush exited with {p.returncode}; its records "
              "stay in the journal for the next flush", file=sys.stderr)


try:  # a Hydra callback (conf/config.yaml: hydra.callbacks): one invocation id per multirun
    from hydra.experimental.callback import Callback as _HydraCallback
except Exception:  # pragma: no cover - hydra is a dependency
    _HydraCallback = object  # type: ignore[assignment,misc]


class SweepInvocation(_HydraCallback):  # type: ignore[misc,valid-type]
    """At the start of a multirun, in the launching process, export ``NBV_INVOCATION`` (unless
    already set, e.g. by Snakemake): launchers that run every job in a process of its own
    (hydra-submitit-launcher on SLURM or locally) pass it on, so the sweep's runs share one parent."""

    def on_multirun_start(self, config, **kwargs) -> None:
        os.environ.setdefault("NBV_INVOCATION", "sweep-" + time.strftime("%Y%m%d-%H%M%S")
                              + f"-{os.getpid()}")


def main(argv: list[str] | None = None) -> int:
    """``python -m nbv.tracking flush [--no-wait] [--nice N]``: log the journal's records now."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m nbv.tracking", description=main.__doc__)
    ap.add_argument("command", choices=["flush"])
    ap.add_argument("--no-wait", action="store_true",
                    help="return at once when another process is flushing")
    ap.add_argument("--nice", type=int, default=0, metavar="N",
                    help="lower this process's CPU priority by N first (os.nice)")
    a = ap.parse_args(argv)
    if a.nice:
        os.nice(a.nice)
    try:
        n = flush_journal(block=not a.no_wait)
    except NBVError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"logged {n} journalled run{'s' if n != 1 else ''}")
    return 0


if __name__ == "__main__":
    from .app import exit_on_interrupt

    exit_on_interrupt()     # Ctrl-C: out at once; the records wait for the next flush (onerror's)
    raise SystemExit(main())
