"""The dashboard in a real browser (headless chromium, as tests/service/test_dashboard_browser.py) for
a registry holding a task with no simulator: its continual-matrix cell and its tasks-table row say
"not evaluable", not 0 and not "not evaluated", and the 7-dim task beside it shows its measurement."""

from __future__ import annotations

from pathlib import Path

import pytest

from service.registry import Registry
from tests.service.fixtures import StageBuilt, register_built
from tests.service.test_dashboard_browser import (  # noqa: F401 - fixtures, used by name
    Served,
    browser,
    chromium_installed,
    console_errors,
    count,
    marks,
    served,
    shots,
    text,
    wait,
)
from tests.service.test_embodiments import arm_stage  # noqa: F401 - a fixture, used by name

pytestmark = pytest.mark.browser


def test_not_evaluable_cells_in_a_browser(
    registry: Registry,
    stage_outputs: dict[str, StageBuilt],
    arm_stage: StageBuilt,  # noqa: F811
    served: Served,  # noqa: F811
    browser,  # noqa: ANN001, F811
    shots: Path,  # noqa: F811
) -> None:
    register_built(registry, "job-a", stage_outputs["a"])
    register_built(registry, "job-arm6", arm_stage)
    registry.add_evaluation(
        "eval-a", "a", 1, {"success_rate": 0.75, "n_episodes": 4, "successes": 3, "ci95": [0.3, 0.95]}
    )
    d = browser
    d.get(served.url + "/dashboard")
    wait(d, lambda d: count(d, '[data-chart="matrix"][data-rendered] svg.marks') == 1, what="the matrix")
    wait(
        d, lambda d: count(d, '[data-chart="success"][data-rendered] svg.marks') == 1, what="the tasks chart"
    )

    # rows: after stage 1 (a only), after stage 2 (a, arm6); a is measured in both (the same version)
    assert marks(d, "matrix", "cell") == 2
    assert marks(d, "matrix", "noeval") == 1  # arm6 after stage 2
    assert text(d, '[data-chart="matrix"] g.nosim_marks text') == "no simulator"
    unmeasured = d.execute_script(
        "return Array.from(document.querySelectorAll(arguments[0])).map(e => e.textContent)",
        '[data-chart="matrix"] g.unmeasured_marks text',
    )
    assert "v1: not evaluable" in unmeasured and not [t for t in unmeasured if "not evaluated" in t]

    row = d.find_element("css selector", '#view-tasks table.tasks tr[data-task="arm6"]').text
    assert "not evaluable" in row and "no simulator" in row and "sdp evaluate" not in row
    notes = d.execute_script(
        "return Array.from(document.querySelectorAll(arguments[0])).map(e => e.textContent)",
        '[data-chart="success"] svg text',
    )
    assert "not evaluable (no simulator)" in notes
    assert console_errors(d) == []
    d.find_element("id", "view-continual").screenshot(str(shots / "dashboard-continual-not-evaluable.png"))
