"""Screenshot of the MLflow UI on a results folder's runs (docs/figures/mlflow_ui.png).

    bash scripts/setup.sh --ui     # once: Debian's chromium and Playwright (the `ui` extra)
    .venv/bin/python scripts/mlflow_screenshot.py --experiment nbv-quick --out docs/figures/mlflow_ui.png

Starts ``mlflow ui --workers 1`` on ``results/mlflow.db`` at a free port on 127.0.0.1, opens the
address nbv prints at a workflow's end (:func:`nbv.mlflow_store.ui_url`: the experiment's saved
view "nbv: training curves" in MLflow 3.18's model-training view, the training runs as rows beside
their per-epoch curves; ``--mode TABLE`` for the table alone) in headless Chromium driven by
Playwright, waits for the runs to show, saves the PNG and stops the server.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from nbv.mlflow_store import ui_url  # noqa: E402

# a fresh browser profile: keep MLflow's assistant panel from opening over the page
QUIET_UI = ("localStorage.setItem('mlflow.assistant.fab.autoOpenedOnFirstLoad_v1', 'true');"
            "localStorage.setItem('mlflow.assistant.panelOpen_v1', 'false');")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--store", default=str(REPO / "results" / "mlflow.db"))
    ap.add_argument("--experiment", default="nbv-quick")
    ap.add_argument("--out", default=str(REPO / "docs" / "figures" / "mlflow_ui.png"))
    ap.add_argument("--size", default="1600,1000")
    ap.add_argument("--mode", default="CHART", choices=["CHART", "TABLE"],
                    help="CHART: the runs beside their charts; TABLE: the runs table alone")
    ap.add_argument("--wait-for", default="train/",
                    help="text the page must show before the shot (a run name's start)")
    a = ap.parse_args()
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        print("error: needs Playwright: run `bash scripts/setup.sh --ui`", file=sys.stderr)
        return 2
    browser_exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if not browser_exe:
        print("error: needs Chromium (Debian package chromium): run `bash scripts/setup.sh --ui`",
              file=sys.stderr)
        return 2
    if not Path(a.store).is_file():
        print(f"error: --store {a.store}: no such MLflow database", file=sys.stderr)
        return 2
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    server = subprocess.Popen([str(Path(sys.executable).parent / "mlflow"), "ui",
                               "--backend-store-uri", f"sqlite:///{Path(a.store).resolve()}",
                               "--host", "127.0.0.1", "--port", str(port), "--workers", "1"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True,
                              env={**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"})
    try:
        for _ in range(240):
            try:
                with urllib.request.urlopen(url + "/health", timeout=2):
                    break
            except OSError:
                time.sleep(0.5)
        q = urllib.parse.urlencode({"experiment_name": a.experiment})
        try:
            with urllib.request.urlopen(f"{url}/api/2.0/mlflow/experiments/get-by-name?{q}") as r:
                exp = json.loads(r.read())["experiment"]["experiment_id"]
        except urllib.error.HTTPError:
            print(f"error: --experiment {a.experiment}: not in {a.store}", file=sys.stderr)
            return 2
        page_url = ui_url(url, exp).replace("compareRunsMode=CHART", f"compareRunsMode={a.mode}")
        w, h = (int(x) for x in a.size.split(","))
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=browser_exe, args=["--no-sandbox"])
            try:
                page = browser.new_page(viewport={"width": w, "height": h})
                page.add_init_script(QUIET_UI)
                page.goto(page_url)
                page.get_by_text(a.wait_for).first.wait_for(timeout=120_000)
                time.sleep(3)                   # the charts draw after the rows
                page.screenshot(path=a.out)
            finally:
                browser.close()
        print(f"wrote {a.out} ({page_url})")
    finally:
        os.killpg(server.pid, signal.SIGKILL)
        server.wait()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
