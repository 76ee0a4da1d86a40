"""The dashboard in a real browser: headless Debian chromium driven by selenium through Debian's
chromedriver, against the app served by uvicorn on 127.0.0.1 with a real registry (SQLite, and
PostgreSQL when it is reachable) holding a base and a continual stage with their success curves and
an evaluation with a routing trace. The charts are Vega-Lite, drawn by the vendored vega-embed from
the JSON views: the test reads the marks Vega drew (named layers of service/static/charts*.js) and
the tooltips it shows.

Screenshots of every view go to $SDP_SCREENSHOT_DIR (default: the test's tmp dir).
"""

from __future__ import annotations

import os
import shutil
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import uvicorn

from service.api.dashboard import STATIC
from service.app import create_app
from service.registry import Registry
from service.settings import Settings
from tests.needs import missing_service
from tests.service.fixtures import StageBuilt
from tests.service.test_dashboard import Library, build_library

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"
FLAGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-dev-shm-usage",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--window-size=1400,1000",
]
VIEWS = ("tasks", "usage", "skills", "continual", "pool", "jobs")

pytestmark = pytest.mark.browser


@pytest.fixture(autouse=True)
def chromium_installed() -> None:
    """Skip without chromium and chromedriver; under CI=true that fails instead (tests/needs.py)."""
    if not (os.path.exists(CHROMIUM) and os.path.exists(CHROMEDRIVER)):
        missing_service("needs Debian's chromium and chromedriver (`make system-deps`); not installed here")


class Served:
    """The app under uvicorn in a thread, on a free port of 127.0.0.1."""

    def __init__(self, settings: Settings):
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.url = f"http://127.0.0.1:{self.sock.getsockname()[1]}"
        config = uvicorn.Config(create_app(settings), log_level="warning", lifespan="on")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)

    def __enter__(self) -> Served:
        self.thread.start()
        deadline = time.monotonic() + 30
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.05)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(10)
        self.sock.close()


@pytest.fixture
def served(settings: Settings) -> Iterator[Served]:
    with Served(settings) as s:
        yield s


@pytest.fixture
def browser(tmp_path: Path) -> Iterator:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in FLAGS:
        opts.add_argument(flag)
    profile = tmp_path / "chromium-profile"
    profile.mkdir()
    opts.add_argument(f"--user-data-dir={profile}")
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    driver.set_page_load_timeout(30)
    try:
        yield driver
    finally:
        driver.quit()


@pytest.fixture
def shots(tmp_path: Path, db_url: str) -> Path:
    root = Path(os.environ.get("SDP_SCREENSHOT_DIR") or tmp_path / "screenshots")
    out = root if db_url.startswith("sqlite") else root / "postgresql"
    out.mkdir(parents=True, exist_ok=True)
    return out


def console_errors(driver) -> list[dict]:  # noqa: ANN001
    """Errors and warnings on the console (Vega logs a spec's problems as warnings)."""
    return [e for e in driver.get_log("browser") if e["level"] in ("SEVERE", "ERROR", "WARNING")]


def wait(driver, condition, timeout: float = 10.0, what: str = "condition"):  # noqa: ANN001, ANN201
    from selenium.webdriver.support.ui import WebDriverWait

    return WebDriverWait(driver, timeout, poll_frequency=0.1).until(condition, message=f"waiting for {what}")


def count(driver, css: str) -> int:  # noqa: ANN001
    return int(driver.execute_script("return document.querySelectorAll(arguments[0]).length", css))


def text(driver, css: str) -> str:  # noqa: ANN001
    """textContent of the first match ('' if none), read in one script: no stale element handles
    when the page swaps a fragment meanwhile."""
    return str(
        driver.execute_script(
            "var e = document.querySelector(arguments[0]); return e ? e.textContent : ''", css
        )
    )


def screenshot_views(driver, out: Path, prefix: str = "dashboard") -> None:  # noqa: ANN001
    """Each view as its own PNG (the window is made as tall as the page so nothing is cut off)."""
    height = driver.execute_script("return document.documentElement.scrollHeight")
    driver.set_window_size(1400, min(height + 40, 12000))
    driver.find_element("id", "overview").screenshot(str(out / f"{prefix}-overview.png"))
    for view in VIEWS:
        driver.find_element("id", f"view-{view}").screenshot(str(out / f"{prefix}-{view}.png"))
    driver.set_window_size(1400, 1000)


CHARTS = {  # chart containers per view once vega-embed drew them, and their named marks
    "tasks": ["success"],
    "usage": ["heatmap", "histogram", "histogram"],
    "skills": ["skills"],
    "continual": ["matrix", "curves"],
    "pool": ["growth", "membership"],
    "jobs": ["loss"],
}


def marks(driver, chart: str, name: str) -> int:  # noqa: ANN001
    """Items of the Vega mark `name` (a named layer of charts*.js) drawn in the chart(s) `chart`."""
    return count(
        driver,
        f'[data-chart="{chart}"] svg g.{name}_marks > path, [data-chart="{chart}"] svg g.{name}_marks > text',
    )


def hover(driver, css: str, index: int = 0) -> str:  # noqa: ANN001
    """Moves the pointer onto the index-th element matching css; returns the text of vega-embed's
    tooltip once it shows."""
    from selenium.webdriver.common.action_chains import ActionChains

    ActionChains(driver).move_to_element(driver.find_elements("css selector", css)[index]).perform()
    return str(
        wait(
            driver,
            lambda d: d.execute_script(
                "var t = document.getElementById('vg-tooltip-element');"
                "return t && t.classList.contains('visible') && t.textContent"
            ),
            what=f"the tooltip of {css}",
        )
    )


def test_dashboard_in_a_browser(
    registry: Registry, stage_outputs: dict[str, StageBuilt], served: Served, browser, shots: Path
) -> None:
    lib: Library = build_library(registry, stage_outputs)
    d = browser
    d.get(served.url + "/dashboard")
    n_charts = sum(len(c) for c in CHARTS.values())
    wait(d, lambda d: count(d, "[data-chart][data-rendered] svg.marks") == n_charts, what="every chart drawn")
    d.execute_script("window.__sdpNoReload = true")
    pinned = [line.split()[1] for line in (STATIC / "vendor.txt").read_text().splitlines()]
    assert d.execute_script("return [vega.version, vegaLite.version, vegaEmbed.version]") == pinned

    # every view renders its tables and its Vega-Lite charts, drawn from its JSON
    assert count(d, ".error") == count(d, "#poll-error")  # no view failed (the hidden poll banner aside)
    for view, names in CHARTS.items():
        got = d.execute_script(
            "return Array.from(document.querySelectorAll(arguments[0])).map(e => e.dataset.chart)",
            f"#view-{view} [data-chart]",
        )
        assert got == names, view
    assert count(d, "#view-tasks tbody tr") == 2 and marks(d, "success", "success") == 2
    assert marks(d, "heatmap", "cell") == 10 and marks(d, "heatmap", "na") == 2  # a cannot select 4, 5
    assert marks(d, "histogram", "bars") == 4 + 6
    assert count(d, '[data-chart="skills"] g.series_marks') == 6  # a line per candidate expert
    assert marks(d, "matrix", "cell") == 3 and marks(d, "matrix", "fell") == 1
    assert text(d, '[data-chart="matrix"] g.fell_marks text') == "▼15"
    assert marks(d, "curves", "point") == 6 and marks(d, "curves", "band") == 2  # 2 stages x 3 points
    assert marks(d, "growth", "bar") == 3 and marks(d, "membership", "dot") == 10
    assert marks(d, "loss", "series") == 1
    assert "MuJoCo simulation became unstable" in d.find_element("css selector", "#view-jobs .job-error").text

    # the metrics table beside the matrix: b is the last task, so it has no NBT ("–", not 0)
    b_row = d.find_elements("css selector", '#view-continual table.metrics tr[data-task="b"] td')
    assert [c.text for c in b_row][2:4] == ["–", "–"]
    assert count(d, "#view-continual table.metrics tbody tr") == 2

    # tooltips: the value under the pointer
    tip = hover(d, '[data-chart="matrix"] g.cell_marks > path', 0)  # a after stage 1
    assert "90.0%" in tip and "evaluation" in tip
    tip = hover(d, '[data-chart="curves"] g.point_marks > path', 2)  # a at step 12 of 12
    assert "90.0%" in tip and "12" in tip
    tip = hover(d, '[data-chart="heatmap"] g.na_marks > path', 0)
    assert "cannot select" in tip
    tip = hover(d, '[data-chart="loss"] g.hover_marks > path', 5)  # the last of 6 reported points
    assert "50" in tip and f"{1.2 / (1 + 50 / 8):.4g}" in tip

    # the layer selectors fetch the other layer without a reload, and its charts are redrawn
    from selenium.webdriver.support.ui import Select

    for view, chart in (("usage", "heatmap"), ("skills", "skills"), ("pool", "membership")):
        Select(d.find_element("css selector", f'#view-{view} select[data-param="layer"]')).select_by_value(
            "1"
        )
        wait(
            d,
            lambda d, c=chart: "layer 1" in text(d, f'[data-chart="{c}"][data-rendered] .role-title-text'),
            what=f"{view} at layer 1",
        )
    assert marks(d, "heatmap", "cell") + marks(d, "heatmap", "na") == 2 * 6

    # a running job's progress bar moves without a reload (read through JS: the poller may swap
    # the card's element when it re-renders the loss curve)
    bar = f'#view-jobs .job[data-job="{lib.running_job}"] .progress'

    def progress(d) -> tuple[float, float]:  # noqa: ANN001
        got = d.execute_script(
            "var b = document.querySelector(arguments[0]);"
            "return b ? [b.getAttribute('aria-valuenow'), b.querySelector('.fill').style.width] : null",
            bar,
        )
        return (float(got[0]), float(got[1].rstrip("%"))) if got else (-1.0, -1.0)

    assert progress(d) == (pytest.approx(25.0), pytest.approx(25.0))  # (aria-valuenow, CSS width in %)
    registry.update_progress(lib.running_job, {"step": 150, "total_steps": 200, "loss": 0.05, "eta_s": 40})
    wait(d, lambda d: progress(d)[0] == pytest.approx(75.0), what="the progress bar to reach 75%")
    assert progress(d)[1] == pytest.approx(75.0)
    assert d.execute_script("return window.__sdpNoReload === true")  # same document: no reload
    assert console_errors(d) == []
    screenshot_views(d, shots)

    # an API error is shown as a readable message, in the view that asked
    d.execute_script(
        "var s = document.querySelector('#view-usage select[data-param=\"layer\"]');"
        "var o = document.createElement('option'); o.value = '7'; s.appendChild(o); s.value = '7';"
        "s.dispatchEvent(new Event('change', {bubbles: true}));"
    )
    msg = wait(
        d,
        lambda d: (
            d.find_elements("css selector", "#view-usage .error")
            and d.find_element("css selector", "#view-usage .error")
        ),
        what="the error message",
    ).text
    assert "Could not load expert usage: HTTP 422" in msg and "layer must be in [0, 1], got 7" in msg


def test_empty_registry_in_a_browser(served: Served, browser, shots: Path) -> None:
    d = browser
    d.get(served.url + "/dashboard")
    wait(d, lambda d: count(d, "section.view") == len(VIEWS), what="the six views")
    start = d.find_element("id", "getting-started").text
    assert "sdp demos generate --task lift --episodes 100 --out lift.hdf5" in start
    assert "sdp learn lift --dataset lift.hdf5" in start
    assert count(d, "section.view .empty") == len(VIEWS) and count(d, "[data-chart]") == 0
    time.sleep(1.5)  # a poll of the jobs endpoint happens
    assert console_errors(d) == []
    d.set_window_size(1400, 1400)
    d.find_element("css selector", "main").screenshot(str(shots / "dashboard-empty.png"))
