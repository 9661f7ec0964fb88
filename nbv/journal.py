"""The journal: the MLflow runs of jobs that do not import MLflow.

Under Snakemake (``NBV_TRACKING_JOURNAL``, set by the workflow) the many small per-object jobs
(prepare, render, label) and the dataset index do not import MLflow, which costs each of them
more than its own work (``benchmarks/jobs.py``): :func:`open_record` writes the job's run as a
JSON record under ``<results>/.mlflow-journal/``, and :func:`flush_journal` logs the records as
ordinary runs (their own start and end times, params, metrics, tags and artifacts) at the next
tracked job's start, beside the training and at the invocation's end (:mod:`nbv.tracking`).
"""

from __future__ import annotations

import json
import os
import random
import time
from pathlib import Path
from typing import Any, Iterator

from .io import file_lock
from .mlflow_store import (ensure_experiment, experiment_name, file_ref_tags, invocation_driver,
                           invocation_parent, open_store, results_root, retry, safe_params,
                           tracking_uri)

JOURNAL_ENV = "NBV_TRACKING_JOURNAL"


def journal_dir() -> Path:
    """Where journalled jobs leave their runs until :func:`flush_journal` logs them."""
    return results_root() / ".mlflow-journal"


def journal_active() -> bool:
    """Whether this process's journalled jobs write records instead of opening runs."""
    return os.environ.get(JOURNAL_ENV, "").lower() in ("1", "on", "true")


def _now_ms() -> int:
    return int(time.time() * 1000)


def _write_json(path: Path, record: dict) -> None:
    """Atomically (temporary name, then rename): a reader sees the old record or the new one.
    (Not :func:`nbv.io.write_text`: its temporary name ends in ``.json``, which a concurrent
    flush would take for a record.)"""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(record))
    os.replace(tmp, path)


class JournalRun:
    """A job's run kept as a JSON record (the methods of :class:`nbv.tracking.Run`, no MLflow
    import)."""

    run_id = None

    def __init__(self, path: Path, record: dict):
        self.path, self.record = path, record

    def params(self, params: dict[str, Any]) -> None:
        self.record["params"].update(safe_params(params))

    def metrics(self, metrics: dict[str, float], step: int | None = None) -> None:
        ts = _now_ms()
        self.record["metrics"] += [[k, float(v), ts, int(step or 0)] for k, v in metrics.items()
                                   if v is not None]

    def tags(self, tags: dict[str, Any]) -> None:
        self.record["tags"].update({k: str(v) for k, v in tags.items()})

    def artifact(self, path: str | os.PathLike, subdir: str | None = None) -> None:
        self.record["artifacts"].append([str(Path(path).resolve()), subdir])

    def file_ref(self, key: str, path: str | os.PathLike) -> None:
        self.tags(file_ref_tags(key, path))

    def save(self) -> None:
        _write_json(self.path, self.record)

    def close(self, ok: bool) -> None:
        """The job's end: FINISHED or FAILED, and its end time."""
        self.record["status"], self.record["end_ms"] = ("FINISHED" if ok else "FAILED"), _now_ms()
        self.save()


def open_record(stage: str, preset: str, tags: dict[str, str], name: str) -> JournalRun:
    """A new record of a job's run, RUNNING and saved: a job killed from here on is logged as
    KILLED by the flush."""
    d = journal_dir()
    d.mkdir(parents=True, exist_ok=True)
    rid = f"{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}-{random.getrandbits(32):08x}"
    rec = {"schema": "nbv-journal/1", "id": rid, "uri": tracking_uri(), "preset": preset,
           "stage": stage, "name": name, "invocation": os.environ.get("NBV_INVOCATION"),
           "parent": os.environ.get("NBV_PARENT_RUN_ID"), "driver": invocation_driver(),
           "status": "RUNNING", "start_ms": _now_ms(), "end_ms": None, "tags": dict(tags),
           "params": {}, "metrics": [], "artifacts": []}
    r = JournalRun(d / f"{rid}.json", rec)
    r.save()
    return r


def _chunks(items: list, n: int) -> Iterator[list]:
    for i in range(0, len(items), n):
        yield items[i:i + n]


def flush_journal(block: bool = True) -> int:
    """Log the journal's records as MLflow runs and remove them; return how many were logged.

    A record still RUNNING whose process (this host) is gone becomes a KILLED run; one whose
    process runs, or that another host wrote while RUNNING, waits for a later flush. Records of
    another tracking store are left alone. One flush at a time (a file lock; ``block=False``
    returns 0 at once when another process is flushing). A flush killed midway resumes: the
    record keeps the id of the run it created.
    """
    d = journal_dir()
    if not d.is_dir() or not any(d.glob("*.json")):
        return 0
    with file_lock(d / ".flush.lock", block=block) as lock:     # removed when done
        if lock is None:
            return 0
        uri = tracking_uri()
        open_store()
        flusher = _Flusher()
        done = 0
        for f in sorted(d.glob("*.json")):
            try:
                rec = json.loads(f.read_text())
            except (OSError, ValueError):
                continue                    # removed by a concurrent flush
            if rec.get("uri") == uri and flusher.log(f, rec):
                f.unlink(missing_ok=True)
                done += 1
        return done


class _Flusher:
    """Logs journal records into the tracking store, one MLflow run each; caches the experiment
    of each preset and the parent run of each invocation over one flush."""

    def __init__(self):
        import socket

        from mlflow.tracking import MlflowClient

        self.client = MlflowClient()
        self.host = socket.gethostname()
        self.exps: dict[str, str] = {}
        self.parents: dict[tuple[str, str], str] = {}

    def status(self, rec: dict) -> str | None:
        """The run's final status; None while its process (on this host, or another's) runs."""
        from .app import process_alive

        if rec["status"] != "RUNNING":
            return rec["status"]
        t = rec["tags"]
        if t.get("nbv.host") != self.host or process_alive(int(t["nbv.pid"]),
                                                            t.get("nbv.pid_start") or None):
            return None
        return "KILLED"

    def parent(self, exp: str, rec: dict) -> str | None:
        parent = rec.get("parent")
        if not parent and rec.get("invocation"):
            key = (exp, rec["invocation"])
            if key not in self.parents:
                self.parents[key] = invocation_parent(exp, rec["invocation"], rec["preset"],
                                                      driver=rec.get("driver"))
            parent = self.parents[key]
        return parent

    def log(self, f: Path, rec: dict) -> bool:
        """Log the record ``rec`` of the journal file ``f``; False where it must wait."""
        from mlflow.entities import Metric, Param, RunTag

        status = self.status(rec)
        if status is None:
            return False
        preset, client = rec["preset"], self.client
        if preset not in self.exps:
            self.exps[preset] = ensure_experiment(experiment_name(preset))
        exp = self.exps[preset]
        tags = dict(rec["tags"])
        parent = self.parent(exp, rec)
        if parent:
            tags["mlflow.parentRunId"] = parent
        run_id = rec.get("run_id")
        resumed = bool(run_id)       # a flush killed after create_run: tags may be missing
        if not run_id:
            run = retry(lambda: client.create_run(exp, start_time=rec["start_ms"], tags=tags,
                                                  run_name=rec["name"]))
            run_id = rec["run_id"] = run.info.run_id
            _write_json(f, rec)
        # params, metrics (and the tags, which went with create_run unless resumed) in as few
        # calls as MLflow's limits allow: one for a data job
        params = list(_chunks([Param(k, v) for k, v in rec["params"].items()], 100))
        metrics = list(_chunks([Metric(k, v, ts, step) for k, v, ts, step in rec["metrics"]], 1000))
        tag_chunks = list(_chunks([RunTag(k, v) for k, v in tags.items()], 100)) if resumed else []
        for i in range(max(len(params), len(metrics), len(tag_chunks))):
            batch = [c[i] if i < len(c) else [] for c in (params, metrics, tag_chunks)]
            retry(lambda: client.log_batch(run_id, params=batch[0], metrics=batch[1], tags=batch[2]))
        for path, subdir in rec["artifacts"]:
            if Path(path).is_file():
                retry(lambda: client.log_artifact(run_id, path, subdir))
        retry(lambda: client.set_terminated(run_id, status, end_time=rec["end_ms"] or _now_ms()))
        return True
