"""The skills-over-time view of a camera task in a real browser (headless chromium, as
tests/service/test_dashboard_browser.py): beside the chart, the camera frame of the first step; with
the pointer on a later step, that step's frame. The trace comes from a real robosuite evaluation of a
32x32 two-camera task (test_dashboard_frames.py's fixture)."""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from tests.service.test_act_images import cam_registry  # noqa: F401 - a fixture, used by name
from tests.service.test_dashboard_browser import (  # noqa: F401 - fixtures, used by name
    Served,
    browser,
    chromium_installed,
    console_errors,
    count,
    served,
    shots,
    wait,
)
from tests.service.test_dashboard_frames import camera_trace  # noqa: F401 - a fixture, used by name

pytestmark = pytest.mark.browser
IMG = "#view-skills figure.frame img[data-frame]"


def test_the_frame_of_the_step_under_the_pointer(
    camera_trace: int,  # noqa: F811
    client: TestClient,
    served: Served,  # noqa: F811
    browser,  # noqa: ANN001, F811
    shots: Path,  # noqa: F811
) -> None:
    from selenium.webdriver.common.action_chains import ActionChains

    view = client.get("/dashboard/api/skills").json()
    frames, n_series = view["frames"], len(view["series"])
    d = browser
    d.get(served.url + "/dashboard")
    wait(
        d, lambda d: count(d, '[data-chart="skills"][data-rendered] svg.marks') == 1, what="the skills chart"
    )

    def shown(d) -> list[str]:  # noqa: ANN001
        return d.execute_script(
            "var i = document.querySelector(arguments[0]);"
            "return i ? [i.dataset.step, i.getAttribute('src'), String(i.complete && i.naturalWidth)] : null",
            IMG,
        )

    assert shown(d) == ["0", "data:image/png;base64," + frames[0], "32"]  # the first step's, decoded
    assert count(d, "#view-skills figure.frame figcaption code") == 1

    # the pointer on a point of the last policy call (step 16): its frame replaces the first one
    points = d.find_elements("css selector", '[data-chart="skills"] g.hover_marks > path')
    assert len(points) == 3 * n_series  # (step, expert) points, steps outermost
    ActionChains(d).move_to_element(points[2 * n_series]).perform()
    wait(d, lambda d: shown(d)[0] == "16", what="the frame of step 16")
    assert shown(d) == ["16", "data:image/png;base64," + frames[2], "32"]
    assert "16" in d.find_element("css selector", "#view-skills figure.frame figcaption b").text
    assert console_errors(d) == []
    d.find_element("id", "view-skills").screenshot(str(shots / "dashboard-skills-frame.png"))
