"""The MLflow UI screenshots of docs/analysis.md, taken in a real browser (Chromium via Playwright).

Not a project dependency: run it from its own virtual environment with Playwright and a system
Chromium, against an MLflow UI serving a store with one sweep and its analysis run, e.g.

    python src/main.py -m experiment=smoke mode=baseline,max seed=0,1 \
      tracking.uri=sqlite:///multirun/docs-ui/mlflow.db hydra.sweep.dir=multirun/docs-ui/sweep
    python src/analyze.py --tracking-uri sqlite:///multirun/docs-ui/mlflow.db --out multirun/docs-ui/report
    mlflow ui --backend-store-uri sqlite:///multirun/docs-ui/mlflow.db --port 5077 &
    python3 -m venv /tmp/pw && /tmp/pw/bin/pip install playwright
    /tmp/pw/bin/python scripts/ui_screenshots.py --url http://127.0.0.1:5077 --out /tmp/shots

The run overview is cropped to its metrics and the analysis artifact's local path is blanked
(Pillow) when they are copied into docs/img/.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import urllib.request

from playwright.sync_api import sync_playwright

ML = "workflowType=machine_learning"


def api(base: str, path: str, body: dict | None = None) -> dict:
    req = urllib.request.Request(
        f"{base}/api/2.0/mlflow/{path}",
        data=None if body is None else json.dumps(body).encode(),
        headers={"Content-Type": "application/json"},
    )
    with urllib.request.urlopen(req) as r:
        return json.load(r)


def first_run(
    base: str, experiment: str, order: str = "attributes.start_time ASC"
) -> tuple[str, str]:
    exp = api(base, f"experiments/get-by-name?experiment_name={experiment}")["experiment"]
    runs = api(base, "runs/search", {"experiment_ids": [exp["experiment_id"]], "order_by": [order]})
    return exp["experiment_id"], runs["runs"][0]["info"]["run_id"]


def close_assistant(pg) -> None:
    for el in pg.query_selector_all("button[aria-label=Close]"):
        with contextlib.suppress(Exception):  # not every Close button is visible
            el.click(timeout=2000)
    pg.wait_for_timeout(800)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="http://127.0.0.1:5077")
    ap.add_argument("--experiment", default="qmax-cartpole")
    ap.add_argument("--chromium", default="/usr/bin/chromium")
    ap.add_argument("--out", default="/tmp/shots")
    a = ap.parse_args()
    exp, run = first_run(a.url, a.experiment)
    ana_exp, ana = first_run(a.url, f"{a.experiment}-analysis", "attributes.start_time DESC")
    with sync_playwright() as p:
        br = p.chromium.launch(executable_path=a.chromium, args=["--no-sandbox"])
        pg = br.new_context(viewport={"width": 1440, "height": 900}).new_page()

        def shot(path: str, name: str, wait: int = 6000) -> None:
            pg.goto(a.url + path)
            pg.wait_for_timeout(wait)
            close_assistant(pg)
            pg.screenshot(path=f"{a.out}/{name}.png")

        shot("/", "ui-start-page")
        shot(f"/#/experiments/{exp}?{ML}", "ui-runs-table")
        pg.locator("label:has(input[value=CHART])").click(force=True)
        pg.wait_for_timeout(5000)
        pg.get_by_placeholder("Search metric charts").fill("target_mean")
        pg.wait_for_timeout(3000)
        pg.screenshot(path=f"{a.out}/ui-chart-target-mean.png")
        shot(f"/#/experiments/{exp}/runs/{run}?{ML}", "ui-run-overview")
        pg.goto(f"{a.url}/#/experiments/{ana_exp}/runs/{ana}/artifacts?{ML}")
        pg.wait_for_timeout(6000)
        close_assistant(pg)
        pg.get_by_text("figure2_targets_success.png").click()
        pg.wait_for_timeout(4000)
        pg.screenshot(path=f"{a.out}/ui-analysis-figure2.png")
        br.close()


if __name__ == "__main__":
    main()
