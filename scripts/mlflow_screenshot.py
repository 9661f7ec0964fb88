"""Screenshot of the MLflow UI on a results folder's runs (docs/figures/mlflow_ui.png).

    .venv/bin/python scripts/mlflow_screenshot.py --experiment nbv-quick --out docs/figures/mlflow_ui.png

Starts ``mlflow ui --workers 1`` on ``results/mlflow.db`` at a free port on 127.0.0.1, opens the
experiment's runs table (filtered to the training runs, so they show without unfolding their
parent) in headless Chromium (Debian package ``chromium``: a documentation tool, not a dependency
of the project), saves the PNG and stops the server.
"""

from __future__ import annotations

import argparse
import json
import shutil
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--store", default=str(REPO / "results" / "mlflow.db"))
    ap.add_argument("--experiment", default="nbv-quick")
    ap.add_argument("--filter", default="tags.nbv.rule = 'train'")
    ap.add_argument("--out", default=str(REPO / "docs" / "figures" / "mlflow_ui.png"))
    ap.add_argument("--size", default="1600,900")
    ap.add_argument("--mode", default="TABLE", help="TABLE | CHART (the runs' metric charts)")
    ap.add_argument("--run", default=None,
                    help="open this run's page instead (its name, e.g. train/nbvnet/example)")
    ap.add_argument("--tab", default="model-metrics", help="the run page's tab")
    a = ap.parse_args()
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if not browser:
        print("error: needs Chromium (Debian: apt-get install chromium)", file=sys.stderr)
        return 2
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    server = subprocess.Popen([str(Path(sys.executable).parent / "mlflow"), "ui",
                               "--backend-store-uri", f"sqlite:///{Path(a.store).resolve()}",
                               "--host", "127.0.0.1", "--port", str(port), "--workers", "1"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)
    try:
        for _ in range(240):
            try:
                with urllib.request.urlopen(url + "/health", timeout=2):
                    break
            except OSError:
                time.sleep(0.5)
        q = urllib.parse.urlencode({"experiment_name": a.experiment})
        with urllib.request.urlopen(f"{url}/api/2.0/mlflow/experiments/get-by-name?{q}") as r:
            exp = json.loads(r.read())["experiment"]["experiment_id"]
        page = f"{url}/#/experiments/{exp}/runs?" + urllib.parse.urlencode(
            {"searchFilter": a.filter, "compareRunsMode": a.mode}, quote_via=urllib.parse.quote)
        if a.run:
            body = json.dumps({"experiment_ids": [exp], "max_results": 1,
                               "filter": f"attributes.run_name = '{a.run}'"}).encode()
            req = urllib.request.Request(f"{url}/api/2.0/mlflow/runs/search", data=body,
                                         headers={"Content-Type": "application/json"})
            with urllib.request.urlopen(req) as r:
                run_id = json.loads(r.read())["runs"][0]["info"]["run_id"]
            page = f"{url}/#/experiments/{exp}/runs/{run_id}/{a.tab}"
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu",
                        "--hide-scrollbars", f"--window-size={a.size}",
                        "--virtual-time-budget=20000", f"--screenshot={a.out}", page],
                       check=True, capture_output=True, timeout=180)
        print(f"wrote {a.out} ({page})")
    finally:
        import os
        import signal

        os.killpg(server.pid, signal.SIGKILL)
        server.wait()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
