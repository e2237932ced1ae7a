"""The pages the app serves, in a real browser (headless Chromium driven by playwright): ``/docs`` and
``/redoc`` load nothing from outside, and ``/ui`` (with an API key) plots every curve of a finished job of
each kind. Screenshots go to the test's tmp dir. Skipped, saying why, only where there is no Chromium."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlparse

import httpx
import pytest

from api_tests.helpers import arx_record, upload_json, wait_for
from api_tests.stack import Stack
from sysid.subspace.examples import two_link_arm

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _no_chromium_reason() -> str:
    """Why there is no Chromium: what ``make install`` (scripts/install_chromium.sh) found, if it ran."""
    why = Path(__file__).resolve().parents[1] / ".venv" / "chromium-install.txt"
    if why.is_file():
        return why.read_text(encoding="utf-8").strip()
    return "no Chromium on this machine (make install installs Debian's chromium where apt-get is usable)"


pytestmark = pytest.mark.skipif(CHROMIUM is None, reason=_no_chromium_reason() if CHROMIUM is None else "")
KEY = "ui-test-key-0123456789"
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


@pytest.fixture(scope="module")
def keyed_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    with Stack(tmp_path_factory.mktemp("ui"), workers=2, extra_env={"SYSID_API_KEYS": KEY}) as s:
        yield s


@pytest.fixture(scope="module")
def browser() -> Iterator:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS, headless=True)
        yield b
        b.close()


@pytest.fixture(scope="module")
def finished_jobs(keyed_stack: Stack) -> dict[str, str]:
    """One succeeded job of each kind: kind -> job id."""
    with httpx.Client(
        base_url=keyed_stack.url, timeout=60, headers={"Authorization": f"Bearer {KEY}"}
    ) as api:
        arx = upload_json(api, arx_record(n=2000, seed=1))["id"]
        arm = two_link_arm(0, snr=50, n_samples=2000)
        channels = {f"r{i}": arm.r[:, i].tolist() for i in range(2)} | {
            f"y{i}": arm.y[:, i].tolist() for i in range(4)
        }
        loop = upload_json(api, {"name": "arm", "dt": arm.dt, "channels": channels})["id"]
        specs = {
            "order_sweep": {"record_id": arx, "inputs": ["u"], "outputs": ["y"], "params": {"max_order": 6}},
            "lp_check": {
                "record_id": arx,
                "inputs": ["u"],
                "outputs": ["y"],
                "params": {"p": 3, "q": 2, "domain": "discrete"},
            },
            "closed_loop_subspace": {
                "record_id": loop,
                "outputs": ["y0", "y1", "y2", "y3"],
                "references": ["r0", "r1"],
                "params": {"order": 4, "hankel_rows": 10},
            },
        }
        jobs = {}
        for kind, spec in specs.items():
            r = api.post("/v1/jobs", json={"kind": kind, **spec})
            assert r.status_code == 202, r.text
            jobs[kind] = r.json()["id"]
        for kind, job_id in jobs.items():
            assert wait_for(api, job_id, timeout=180)["status"] == "succeeded", kind
        return jobs


def outside_requests(page, base: str) -> list[str]:
    """Abort and collect every request the page makes to another origin."""
    host = urlparse(base).netloc
    seen: list[str] = []

    def check(route) -> None:
        if urlparse(route.request.url).netloc != host:
            seen.append(route.request.url)
            route.abort()
        else:
            route.continue_()

    page.route("**/*", check)
    return seen


def test_docs_and_redoc_work_offline(keyed_stack: Stack, browser, tmp_path: Path):
    page = browser.new_page()
    outside = outside_requests(page, keyed_stack.url)
    page.goto(keyed_stack.url + "/docs")
    page.wait_for_selector(".swagger-ui .info .title", timeout=30_000)
    assert "sysid service" in page.inner_text(".swagger-ui .info .title")
    assert page.locator(".opblock").count() > 20  # every operation rendered from the contract
    page.screenshot(path=str(tmp_path / "docs.png"))
    page.goto(keyed_stack.url + "/redoc")
    page.wait_for_selector("h1", timeout=30_000)
    assert "sysid service" in page.inner_text("h1")
    page.screenshot(path=str(tmp_path / "redoc.png"))
    assert outside == []
    page.close()


CHART_STATE = """() => Object.entries(window.sysidCharts).map(([name, u]) => {
  const c = u.ctx.canvas, px = u.ctx.getImageData(0, 0, c.width, c.height).data;
  let drawn = 0;
  for (let i = 3; i < px.length; i += 4) if (px[i] > 0) drawn++;
  const points = u.data.slice(1).map(s => s.filter(v => v !== null && Number.isFinite(v)).length);
  return {name, drawn, points, x_label: u.axes[0].label, y_label: u.axes[1].label,
          series: u.series.slice(1).map(s => s.label)};
})"""


@pytest.mark.parametrize("kind", ["order_sweep", "lp_check", "closed_loop_subspace"])
def test_results_page_plots_every_curve(keyed_stack: Stack, browser, finished_jobs, kind, tmp_path: Path):
    job_id = finished_jobs[kind]
    with httpx.Client(base_url=keyed_stack.url, headers={"Authorization": f"Bearer {KEY}"}) as api:
        curves = [c["name"] for c in api.get(f"/v1/jobs/{job_id}/curves").json()["curves"]]
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    outside = outside_requests(page, keyed_stack.url)
    page.goto(f"{keyed_stack.url}/ui#job={job_id}")
    page.wait_for_selector("#status.error", timeout=30_000)  # no key yet: the API answers 401
    assert "401" in page.inner_text("#status")
    page.fill("#api-key", KEY)
    page.click("#key-form button")
    page.wait_for_selector("#job[data-ready=true]", timeout=60_000)
    assert job_id in page.inner_text("#jobs") and kind in page.inner_text("#job h2")
    state = page.evaluate(CHART_STATE)
    assert sorted(s["name"] for s in state) == sorted(curves) and curves
    for s in state:
        assert s["drawn"] > 500, s  # the canvas has lines on it, not just a blank plot
        assert any(n > 1 for n in s["points"]), s
        assert s["x_label"] and s["y_label"] and all(s["series"]), s
    assert "selected_order" in page.inner_text("table.summary") or kind != "order_sweep"
    page.screenshot(path=str(tmp_path / f"ui-{kind}.png"), full_page=True)
    assert outside == []
    page.close()
