"""MLflow tracking shared by every step: one run per job, grouped per workflow invocation.

* Store: ``$MLFLOW_TRACKING_URI`` when set (e.g. an ``mlflow server`` on 127.0.0.1), else the
  embedded SQLite store ``sqlite:///<results>/mlflow.db`` with artifacts under
  ``<results>/mlartifacts``.
* Grouping: the workflow's ``onstart`` creates the experiment and a parent run once, and exports
  ``NBV_PARENT_RUN_ID`` / ``NBV_INVOCATION``; every job's run is a child of it (tag
  ``mlflow.parentRunId``) and carries the tag ``nbv.invocation``.
* SQLite locks: every call goes through :func:`retry` (exponential backoff on "database is locked").
* Journal: under Snakemake (``NBV_TRACKING_JOURNAL``, set by the workflow) the many small
  per-object jobs (prepare, render, label) and the dataset index do not import MLflow, which
  costs them ~5 s each: they write their run as a JSON record under
  ``<results>/.mlflow-journal/``, and :func:`flush_journal`
  logs the records as ordinary runs (their own start and end times, params, metrics, tags and
  artifacts) at the next tracked job's start and at the invocation's end.
* Secrets: params whose key looks like a credential are redacted; URIs lose their user:password.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import re
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any, Callable, Iterator, TypeVar

from .io import NBVError, sha256_file

T = TypeVar("T")
REPO = Path(__file__).resolve().parent.parent
SECRET_RE = re.compile(r"(password|passwd|secret|token|api[_-]?key|credential)", re.I)


def results_root() -> Path:
    return Path(os.environ.get("NBV_RESULTS", REPO / "results")).resolve()


def tracking_uri() -> str:
    uri = os.environ.get("MLFLOW_TRACKING_URI")
    if uri:
        return uri
    root = results_root()
    root.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{root / 'mlflow.db'}"


def redact_uri(uri: str) -> str:
    p = urllib.parse.urlsplit(uri)
    if p.password or p.username:
        netloc = p.hostname + (f":{p.port}" if p.port else "")
        return urllib.parse.urlunsplit((p.scheme, netloc, p.path, p.query, p.fragment))
    return uri


def check_tracking(timeout: float = 5.0) -> str:
    """Fail fast, with a clear message, if the tracking server cannot be reached."""
    uri = tracking_uri()
    if uri.startswith(("http://", "https://")):
        # urllib cannot take user:password in the URL (it would read "user" as the host): ask the
        # redacted URL and send the credentials (URL's or MLflow's env variables) as a header
        url = redact_uri(uri).rstrip("/") + "/health"
        req = urllib.request.Request(url)
        p = urllib.parse.urlsplit(uri)
        user = urllib.parse.unquote(p.username or "") or os.environ.get("MLFLOW_TRACKING_USERNAME")
        pw = urllib.parse.unquote(p.password or "") or os.environ.get("MLFLOW_TRACKING_PASSWORD", "")
        if user:
            import base64

            req.add_header("Authorization", "Basic " + base64.b64encode(f"{user}:{pw}".encode()).decode())
        elif os.environ.get("MLFLOW_TRACKING_TOKEN"):
            req.add_header("Authorization", f"Bearer {os.environ['MLFLOW_TRACKING_TOKEN']}")
        try:
            with urllib.request.urlopen(req, timeout=timeout) as r:  # noqa: S310 (http(s) only)
                if r.status != 200:
                    raise NBVError(f"MLFLOW_TRACKING_URI={redact_uri(uri)}: /health answered {r.status}")
        except NBVError:
            raise
        except Exception as e:
            raise NBVError(f"MLFLOW_TRACKING_URI={redact_uri(uri)}: tracking server unreachable "
                           f"({type(e).__name__}: {e}); start it or unset the variable") from e
    return uri


def retry(fn: Callable[[], T], attempts: int = 12, base: float = 0.05) -> T:
    """Call ``fn``, retrying with jittered exponential backoff on SQLite lock/busy errors."""
    for i in range(attempts):
        try:
            return fn()
        except Exception as e:  # MlflowException wraps sqlalchemy.exc.OperationalError
            msg = str(e).lower()
            transient = ("database is locked" in msg or "database is busy" in msg
                         or "unique constraint failed" in msg and "experiments" in msg)
            if not transient or i == attempts - 1:
                raise
            time.sleep(base * (2 ** i) * (0.5 + random.random()))
    raise AssertionError("unreachable")


_STORES_READY: set[str] = set()


def _init_sqlite_store(uri: str) -> None:
    """Create/upgrade a SQLite store's tables under a file lock, once per process.

    MLflow runs its schema migrations when a process first opens a store; two processes opening
    a fresh ``mlflow.db`` at once (a Hydra sweep's first jobs, parallel jobs without ``onstart``)
    both migrate and one fails (``duplicate column name: step``). The lock makes them take turns.
    """
    import fcntl

    from mlflow.tracking import MlflowClient

    db = Path(uri[len("sqlite:///"):]) if uri.startswith("sqlite:///") else None
    if db is None or str(db) in ("", ":memory:"):
        return
    db.parent.mkdir(parents=True, exist_ok=True)
    with open(db.with_name(db.name + ".init.lock"), "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        if not db.exists() or db.stat().st_size == 0:
            # a new store is built under a temporary name and renamed when its schema is complete:
            # MLflow's migrations are not one transaction, and a kill -9 in the middle of them
            # left a half-made mlflow.db that every later run failed on ("table ... exists")
            tmp = db.with_name(f".{db.name}.tmp-{os.getpid()}")
            for old in (tmp, tmp.with_name(tmp.name + "-journal")):
                old.unlink(missing_ok=True)
            try:
                MlflowClient(f"sqlite:///{tmp}").search_experiments(max_results=1)
                os.replace(tmp, db)
            finally:
                for left in (tmp, tmp.with_name(tmp.name + "-journal")):
                    left.unlink(missing_ok=True)
        try:
            retry(lambda: MlflowClient(uri).search_experiments(max_results=1))
        except Exception as e:
            first = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
            raise NBVError(f"MLflow store {db} cannot be read ({type(e).__name__}: {first}): it "
                           f"is damaged or not an MLflow database. Move it away (mv {db} "
                           f"{db}.bad) and rerun to start a new store, or run with "
                           "NBV_TRACKING=off") from None


def _mlflow():
    import mlflow

    uri = tracking_uri()
    p = urllib.parse.urlsplit(uri)
    if p.scheme in ("http", "https") and (p.username or p.password):
        # credentials in the URI go to MLflow's own variables, and MLflow gets the URI without
        # them: it prints "View run ... at: <uri>" into every job's log
        os.environ.setdefault("MLFLOW_TRACKING_USERNAME", urllib.parse.unquote(p.username or ""))
        os.environ.setdefault("MLFLOW_TRACKING_PASSWORD", urllib.parse.unquote(p.password or ""))
        uri = redact_uri(uri)
    mlflow.set_tracking_uri(uri)
    if uri.startswith("sqlite:") and uri not in _STORES_READY:
        _init_sqlite_store(uri)
        _STORES_READY.add(uri)
    return mlflow


def experiment_name(preset: str) -> str:
    return f"nbv-{preset}"


# MLflow 3's UI opens an experiment without this tag on its GenAI overview ("Send your first
# trace"); with it, on the runs table
EXPERIMENT_TAGS = {"mlflow.experimentKind": "custom_model_development"}


def experiment_note(name: str) -> str:
    return (f"nbv results folder `{name[4:] if name.startswith('nbv-') else name}`: one run per "
            "workflow job (prepare, render, label, dataset_summary, train, compare, evaluate, "
            "report), grouped under the run of the `snakemake` invocation that ran them. "
            "Filter with `tags.nbv.rule = 'train'`; models are registered as "
            "`nbv-<preset>-<network>` (example split) and `nbv-<preset>-<network>-object`.")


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


def ensure_experiment(name: str) -> str:
    """Get or create an experiment (artifacts under ``<results>/mlartifacts`` for SQLite)."""
    _mlflow()
    from mlflow.tracking import MlflowClient

    client = MlflowClient()

    def get_or_create() -> str:
        exp = client.get_experiment_by_name(name)
        if exp is not None:
            for k, v in EXPERIMENT_TAGS.items():      # a store made before the tag existed
                if exp.tags.get(k) != v:
                    client.set_experiment_tag(exp.experiment_id, k, v)
            return exp.experiment_id
        art = None
        if tracking_uri().startswith("sqlite:"):
            art = (results_root() / "mlartifacts" / name).as_uri()
        try:
            return client.create_experiment(name, artifact_location=art, tags={
                **EXPERIMENT_TAGS, "mlflow.note.content": experiment_note(name)})
        except Exception:
            exp = client.get_experiment_by_name(name)  # created concurrently
            if exp is None:
                raise
            return exp.experiment_id

    return retry(get_or_create)


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True,
                              text=True, timeout=5).stdout.strip() or "unknown"
    except Exception:
        return "unknown"


def flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    """Nested dict/list -> {'a.b.0': value}."""
    out: dict[str, Any] = {}
    if isinstance(d, dict):
        for k, v in d.items():
            out.update(flatten(v, f"{prefix}{k}."))
    elif isinstance(d, (list, tuple)) and len(d) <= 20:
        for i, v in enumerate(d):
            out.update(flatten(v, f"{prefix}{i}."))
    else:
        out[prefix[:-1]] = d
    return out


def safe_params(params: dict[str, Any]) -> dict[str, str]:
    out = {}
    for k, v in flatten(params).items():
        s = str(v)
        if SECRET_RE.search(k):
            s = "***"
        elif "://" in s:
            s = redact_uri(s)
        out[k[:250]] = s[:6000]
    return out


def tracking_enabled() -> bool:
    return os.environ.get("NBV_TRACKING", "on").lower() not in ("off", "0", "false")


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
    _mlflow()
    exp = ensure_experiment(experiment_name(preset))
    inv = os.environ.get("NBV_INVOCATION") or time.strftime("%Y%m%d-%H%M%S") + f"-{os.getpid()}"
    return _invocation_parent(exp, inv, preset, targets), inv


def end_parent(run_id: str, ok: bool) -> None:
    from mlflow.tracking import MlflowClient

    _mlflow()
    retry(lambda: MlflowClient().set_terminated(run_id, "FINISHED" if ok else "FAILED"))


def _driver() -> dict[str, str] | None:
    """This process's workflow driver (``NBV_DRIVER_*``: the Snakemake process), or None."""
    if not os.environ.get("NBV_DRIVER_PID"):
        return None
    return {"pid": os.environ["NBV_DRIVER_PID"], "start": os.environ.get("NBV_DRIVER_START", ""),
            "host": os.environ.get("NBV_DRIVER_HOST", "")}


def _invocation_parent(exp_id: str, invocation: str, preset: str, targets: str | None = None,
                       driver: dict[str, str] | None = None) -> str:
    """The parent run of (experiment, invocation), created once under a file lock.

    ``driver`` is the invocation's Snakemake process (a journal record's); without it, this
    process's own when ``invocation`` is this process's. A parent created for another invocation
    (a flush of a killed invocation's records) carries that invocation's driver, not this one's,
    and is ended KILLED at once when that driver is known to be gone (or unknown): otherwise it
    would stay RUNNING, tagged with a process that is still alive. An invocation that does still
    run ends its parent itself (:func:`workflow_end`)."""
    import fcntl
    import socket

    from mlflow.tracking import MlflowClient

    from .app import process_alive

    client = MlflowClient()
    locks = results_root() / ".locks"
    locks.mkdir(parents=True, exist_ok=True)
    flt = f"tags.`nbv.invocation` = '{invocation}' and tags.`nbv.rule` = 'workflow'"
    with open(locks / f"parent-{invocation}-{exp_id}.lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        found = retry(lambda: client.search_runs([exp_id], filter_string=flt, max_results=1))
        if found:
            return found[0].info.run_id
        own = invocation == os.environ.get("NBV_INVOCATION")
        if driver is None and own:
            driver = _driver()
        host = socket.gethostname()
        targets = targets or (os.environ.get("NBV_TARGETS") if own else None)
        tags = {"nbv.invocation": invocation, "nbv.preset": preset, "nbv.rule": "workflow",
                "nbv.git_commit": git_commit(), "nbv.host": (driver or {}).get("host") or host}
        if driver:                                 # the Snakemake process of the invocation
            tags["nbv.pid"], tags["nbv.pid_start"] = driver["pid"], driver.get("start", "")
        if targets:
            tags["nbv.targets"] = targets
        run = retry(lambda: client.create_run(exp_id, run_name=" ".join(
            ["workflow", *([targets] if targets else []), invocation]), tags=tags))
        gone = driver is None or (tags["nbv.host"] == host and str(driver["pid"]).isdigit()
                                  and not process_alive(int(driver["pid"]), driver.get("start") or None))
        if not own and gone:
            retry(lambda: client.set_terminated(run.info.run_id, "KILLED"))
        return run.info.run_id


def workflow_start(targets: str | None = None) -> str | None:
    """Snakemake ``onstart``: fail fast on an unreachable or unreadable store, create the store
    and the experiments once (parallel jobs must not race on them), mark the runs of killed
    processes KILLED; return the invocation id (None with tracking off: nothing is opened)."""
    if targets:
        os.environ["NBV_TARGETS"] = targets      # jobs started from here on inherit it
    if not tracking_enabled():
        return None
    check_tracking()
    for p in ("quick", "paper"):
        ensure_experiment(experiment_name(p))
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

    _mlflow()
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
    _mlflow()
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
    """A job's run kept as a JSON record (the methods of :class:`Run`, no MLflow import)."""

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
        Run.file_ref(self, key, path)  # type: ignore[arg-type]

    def save(self) -> None:
        _write_json(self.path, self.record)


@contextlib.contextmanager
def _journal_run(stage: str, preset: str, cfg: dict[str, Any] | None, tags: dict[str, str],
                 name: str) -> Iterator[JournalRun]:
    d = journal_dir()
    d.mkdir(parents=True, exist_ok=True)
    rid = f"{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}-{random.getrandbits(32):08x}"
    rec = {"schema": "nbv-journal/1", "id": rid, "uri": tracking_uri(), "preset": preset,
           "stage": stage, "name": name, "invocation": os.environ.get("NBV_INVOCATION"),
           "parent": os.environ.get("NBV_PARENT_RUN_ID"), "driver": _driver(), "status": "RUNNING",
           "start_ms": _now_ms(), "end_ms": None, "tags": dict(tags), "params": {},
           "metrics": [], "artifacts": []}
    r = JournalRun(d / f"{rid}.json", rec)
    r.save()                      # a job killed from here on is logged as KILLED by the flush

    def close(ok: bool) -> None:
        rec["status"], rec["end_ms"] = ("FINISHED" if ok else "FAILED"), _now_ms()
        r.save()

    with _job_body(r, stage, cfg, close):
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
    import fcntl
    import socket

    d = journal_dir()
    if not d.is_dir() or not any(d.glob("*.json")):
        return 0
    from .app import process_alive

    with open(d / ".flush.lock", "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | (0 if block else fcntl.LOCK_NB))
        except BlockingIOError:
            return 0
        uri = tracking_uri()
        _mlflow()
        from mlflow.entities import Metric, Param, RunTag
        from mlflow.tracking import MlflowClient

        client = MlflowClient()
        host = socket.gethostname()
        exps: dict[str, str] = {}
        parents: dict[tuple[str, str], str] = {}
        done = 0
        for f in sorted(d.glob("*.json")):
            try:
                rec = json.loads(f.read_text())
            except (OSError, ValueError):
                continue                    # removed by a concurrent flush
            if rec.get("uri") != uri:
                continue
            status = rec["status"]
            if status == "RUNNING":
                t = rec["tags"]
                if t.get("nbv.host") != host or process_alive(int(t["nbv.pid"]), t.get("nbv.pid_start") or None):
                    continue
                status = "KILLED"
            preset = rec["preset"]
            if preset not in exps:
                exps[preset] = ensure_experiment(experiment_name(preset))
            exp = exps[preset]
            tags = dict(rec["tags"])
            parent = rec.get("parent")
            if not parent and rec.get("invocation"):
                key = (exp, rec["invocation"])
                if key not in parents:
                    parents[key] = _invocation_parent(exp, rec["invocation"], preset,
                                                      driver=rec.get("driver"))
                parent = parents[key]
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
            f.unlink(missing_ok=True)
            done += 1
        return done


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
        p = Path(path)
        self.tags({f"output.{key}.path": str(p.resolve()), f"output.{key}.bytes": p.stat().st_size,
                   f"output.{key}.sha256": sha256_file(p)})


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
    MLflow while the network trains, and nothing is logged in the jobs after it.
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
    mlflow = _mlflow()
    flusher = None
    if flush == "background" and journal_active():
        flusher = flush_journal_in_background()
    elif flush and journal_active():
        flush_journal(block=False)
    exp = ensure_experiment(experiment_name(preset))
    parent = os.environ.get("NBV_PARENT_RUN_ID")
    if not parent and os.environ.get("NBV_INVOCATION"):
        parent = _invocation_parent(exp, os.environ["NBV_INVOCATION"], preset)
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
