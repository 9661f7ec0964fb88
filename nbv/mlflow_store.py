"""The MLflow store every run of nbv goes to, and what the runs written to it share.

* Where: ``$MLFLOW_TRACKING_URI`` when set (e.g. an ``mlflow server`` on 127.0.0.1), else the
  embedded SQLite store ``sqlite:///<results>/mlflow.db`` with artifacts under
  ``<results>/mlartifacts``; :func:`open_store` points MLflow at it (a new SQLite store's schema
  is made once, under a file lock).
* SQLite locks: every call goes through :func:`retry` (exponential backoff on "database is locked").
* Experiments (``nbv-<results folder>``) and the parent run of a workflow invocation
  (:func:`invocation_parent`), found or created under a lock.
* Secrets: params whose key looks like a credential are redacted; URIs lose their user:password.

Job runs and the workflow's start and end: :mod:`nbv.tracking`; the journal of the runs of jobs
that do not import MLflow: :mod:`nbv.journal`.
"""

from __future__ import annotations

import os
import random
import re
import subprocess
import time
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any, Callable, TypeVar

from .io import NBVError, file_lock, sha256_file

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
    from mlflow.tracking import MlflowClient

    db = Path(uri[len("sqlite:///"):]) if uri.startswith("sqlite:///") else None
    if db is None or str(db) in ("", ":memory:"):
        return
    db.parent.mkdir(parents=True, exist_ok=True)
    with file_lock(db.with_name(db.name + ".init.lock")):     # removed when done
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


def open_store():
    """The ``mlflow`` module, pointed at this store (:func:`tracking_uri`; a SQLite store's tables
    made once per process)."""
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


# MLflow 3.0-3.x UIs before the GenAI/"Model training" switch open an experiment without this
# tag on their GenAI overview ("Send your first trace"); MLflow 3.18's UI ignores it and follows
# the workflow type instead (:data:`UI_QUERY`). Kept for the older UIs the pin ``mlflow>=3.0``
# allows.
EXPERIMENT_TAGS = {"mlflow.experimentKind": "custom_model_development"}

# The saved view of the runs page that nbv writes on each experiment (the experiment tag
# ``mlflow.sharedViewState.<key>``, which MLflow 3.18's UI lists under *Views* and opens from the
# URL's ``viewStateShareKey``): the training runs as flat rows, best first, with the per-epoch
# curves in the first chart section.
VIEW_KEY = "nbv-training-curves"
VIEW_TAG = "mlflow.sharedViewState." + VIEW_KEY
VIEW_NAME = "nbv: training curves"
# per-epoch step metrics of a training run (nbv.learn.fit), in the order their charts appear
CURVES = ("test_acc", "val_gain", "train_acc", "test_loss", "val_acc", "train_loss", "test_gain",
          "test_top3", "val_top3", "train_top3", "val_loss", "lr", "epoch_seconds")
# its single-value metrics: bar charts, after the curves
SUMMARY = ("best_test_acc", "best_val_gain", "best_val_acc", "best_val_coverage",
           "final_test_acc", "best_epoch", "seconds_per_epoch", "job_seconds")
# What MLflow 3.18's UI reads to choose an experiment's view: the query parameter
# ``workflowType`` of the page's (hash) URL, ``genai`` or ``machine_learning``, else the browser's
# localStorage key ``mlflow.workflowType_v1`` (set by the sidebar's GenAI / Model training
# switch), default ``genai``. ``compareRunsMode=CHART`` opens the runs' charts beside their rows.
UI_QUERY = {"workflowType": "machine_learning", "compareRunsMode": "CHART",
            "viewStateShareKey": VIEW_KEY}


def training_view_state() -> dict[str, Any]:
    """The runs page state of the saved view :data:`VIEW_TAG` (the fields MLflow 3.18's UI keeps
    of a view: search facets and chart layout). The filter ``tags.nbv.rule = 'train'`` with a sort
    other than the start time shows the training runs as rows of their own (the UI nests child
    runs under their parent only when sorted by start time), so each one's curves are charted;
    ``isAccordionReordered`` keeps the curves' section first."""
    line = {"type": "LINE", "runsCountToCompare": 10, "deleted": False, "isGenerated": True,
            "lineSmoothness": 0, "xAxisScaleType": "linear", "scaleType": "linear", "range": {},
            "xAxisKey": "step", "selectedXAxisMetricKey": "", "yAxisKey": "metric",
            "yAxisExpressions": [], "ignoreOutliers": False, "useGlobalXaxisKey": True,
            "useGlobalLineSmoothing": True}
    bar = {"type": "BAR", "runsCountToCompare": 10, "deleted": False, "isGenerated": True}
    charts = ([{**line, "uuid": f"nbv-curve-{k}", "metricSectionId": "nbv-curves",
                "displayName": k, "metricKey": k} for k in CURVES]
              + [{**bar, "uuid": f"nbv-metric-{k}", "metricSectionId": "nbv-model-metrics",
                  "displayName": k, "metricKey": k} for k in SUMMARY])
    sections = [{"uuid": u, "name": n, "display": True, "isReordered": True, "deleted": False,
                 "isGenerated": False}
                for u, n in (("nbv-curves", "Training curves (per epoch)"),
                             ("nbv-model-metrics", "Model metrics"),
                             ("nbv-system-metrics", "System metrics"))]
    return {"searchFilter": "tags.nbv.rule = 'train'", "orderByKey": "metrics.`best_test_acc`",
            "orderByAsc": False, "startTime": "ALL", "lifecycleFilter": "Active",
            "datasetsFilter": [], "modelVersionFilter": "All Runs", "runsHiddenMode": "FIRST_10_RUNS",
            "compareRunCharts": charts, "compareRunSections": sections,
            "isAccordionReordered": True, "hideEmptyCharts": True}


def training_view_tag(created_ms: int) -> str:
    """The value of :data:`VIEW_TAG`: MLflow 3.18's saved-view envelope (name, times in ms, the
    state as a JSON string)."""
    import json

    return json.dumps({"name": VIEW_NAME, "createdAt": created_ms, "updatedAt": created_ms,
                       "state": json.dumps(training_view_state(), separators=(",", ":"))},
                      separators=(",", ":"))


def _view_is_current(value: str | None) -> bool:
    import json

    try:
        return json.loads(json.loads(value)["state"]) == training_view_state()
    except (TypeError, ValueError, KeyError):
        return False


def ui_url(base: str, experiment_id: str | None) -> str:
    """The address that opens experiment ``experiment_id`` in MLflow 3.18's UI at ``base`` (e.g.
    ``http://127.0.0.1:5000``) on its training runs, in the model-training view with the saved
    view :data:`VIEW_TAG`; without an id, the UI's experiment list in that view."""
    q = urllib.parse.urlencode(UI_QUERY if experiment_id else {"workflowType": "machine_learning"})
    path = f"/experiments/{experiment_id}/runs" if experiment_id else "/experiments"
    return f"{base.rstrip('/')}/#{path}?{q}"


def find_experiment(name: str) -> str | None:
    """The id of experiment ``name`` in this store, or None: no such experiment, no embedded
    store yet, or a tracking server that does not answer within seconds (nothing is created)."""
    uri = tracking_uri()
    if uri.startswith("sqlite:///") and not Path(uri[len("sqlite:///"):]).is_file():
        return None
    if uri.startswith(("http://", "https://")):
        try:
            check_tracking(timeout=3.0)           # MLflow's own client retries for minutes
        except NBVError:
            return None
    open_store()
    from mlflow.tracking import MlflowClient

    exp = retry(lambda: MlflowClient().get_experiment_by_name(name))
    return exp.experiment_id if exp is not None else None


def experiment_note(name: str) -> str:
    return (f"nbv results folder `{name[4:] if name.startswith('nbv-') else name}`: one run per "
            "workflow job (prepare, render, label, dataset_summary, train, compare, evaluate, "
            "report), grouped under the run of the `snakemake` invocation that ran them. "
            "Views > 'nbv: training curves' shows the training runs with their per-epoch "
            "curves; models are registered as "
            "`nbv-<preset>-<network>` (example split) and `nbv-<preset>-<network>-object`.")


def ensure_experiment(name: str) -> str:
    """Get or create an experiment (artifacts under ``<results>/mlartifacts`` for SQLite)."""
    open_store()
    from mlflow.tracking import MlflowClient

    client = MlflowClient()

    def get_or_create() -> str:
        exp = client.get_experiment_by_name(name)
        if exp is not None:
            for k, v in EXPERIMENT_TAGS.items():      # a store made before the tag existed
                if exp.tags.get(k) != v:
                    client.set_experiment_tag(exp.experiment_id, k, v)
            if not _view_is_current(exp.tags.get(VIEW_TAG)):   # ... or before this view
                client.set_experiment_tag(exp.experiment_id, VIEW_TAG,
                                          training_view_tag(int(time.time() * 1000)))
            return exp.experiment_id
        art = None
        if tracking_uri().startswith("sqlite:"):
            art = (results_root() / "mlartifacts" / name).as_uri()
        try:
            return client.create_experiment(name, artifact_location=art, tags={
                **EXPERIMENT_TAGS, "mlflow.note.content": experiment_note(name),
                VIEW_TAG: training_view_tag(int(time.time() * 1000))})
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


def invocation_driver() -> dict[str, str] | None:
    """This process's workflow driver (``NBV_DRIVER_*``: the Snakemake process), or None."""
    if not os.environ.get("NBV_DRIVER_PID"):
        return None
    return {"pid": os.environ["NBV_DRIVER_PID"], "start": os.environ.get("NBV_DRIVER_START", ""),
            "host": os.environ.get("NBV_DRIVER_HOST", "")}


def invocation_parent(exp_id: str, invocation: str, preset: str, targets: str | None = None,
                      driver: dict[str, str] | None = None) -> str:
    """The parent run of (experiment, invocation), created once under a file lock.

    ``driver`` is the invocation's Snakemake process (a journal record's); without it, this
    process's own when ``invocation`` is this process's. A parent created for another invocation
    (a flush of a killed invocation's records) carries that invocation's driver, not this one's,
    and is ended KILLED at once when that driver is known to be gone (or unknown): otherwise it
    would stay RUNNING, tagged with a process that is still alive. An invocation that does still
    run ends its parent itself (:func:`nbv.tracking.workflow_end`)."""
    import socket

    from mlflow.tracking import MlflowClient

    from .app import process_alive

    client = MlflowClient()
    locks = results_root() / ".locks"
    locks.mkdir(parents=True, exist_ok=True)
    flt = f"tags.`nbv.invocation` = '{invocation}' and tags.`nbv.rule` = 'workflow'"
    with file_lock(locks / f"parent-{invocation}-{exp_id}.lock"):   # removed when done
        found = retry(lambda: client.search_runs([exp_id], filter_string=flt, max_results=1))
        if found:
            return found[0].info.run_id
        own = invocation == os.environ.get("NBV_INVOCATION")
        if driver is None and own:
            driver = invocation_driver()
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


def file_ref_tags(key: str, path: str | os.PathLike) -> dict[str, Any]:
    """The tags that record a large output by path, size and checksum instead of copying it."""
    p = Path(path)
    return {f"output.{key}.path": str(p.resolve()), f"output.{key}.bytes": p.stat().st_size,
            f"output.{key}.sha256": sha256_file(p)}
