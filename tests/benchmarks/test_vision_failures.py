"""benchmarks/vision_failures.py's episode classes, from the states a rollout's policy calls saw."""

from __future__ import annotations

import numpy as np

from benchmarks.vision_failures import classify, follow_slopes

CUBE = np.array([0.0, 0.0, 0.82])


def calls(eef_path: list[tuple[float, float, float]], grips: list[float], cube_z: list[float]) -> list[dict]:
    return [
        {"obj": CUBE + [0.0, 0.0, dz], "eef": np.array(e, dtype=float), "grip": g}
        for e, g, dz in zip(eef_path, grips, cube_z)
    ]


def test_a_grasp_closed_beside_the_cube_is_a_miss() -> None:
    path = [(0.1, 0.0, 1.0), (0.03, 0.0, 0.83), (0.03, 0.0, 0.83), (0.03, 0.0, 0.95)]
    row = classify(calls(path, [-1, -1, 1, 1], [0, 0, 0, 0]), success=False, steps=200, max_steps=200)
    assert row["outcome"] == "missed"
    assert row["close_call"] == 2
    assert row["close_xy_cm"] == 3.0 and row["close_dz_cm"] == 1.0
    assert row["min_xy_cm"] == 3.0  # the first call was not within 3 cm of the cube's height


def test_never_closing_rising_then_falling_and_success() -> None:
    path = [(0.1, 0.0, 1.0), (0.0, 0.0, 0.83), (0.0, 0.0, 0.9)]
    never = classify(calls(path, [-1, -1, -1], [0, 0, 0]), success=False, steps=200, max_steps=200)
    assert never["outcome"] == "no_close" and "close_xy_cm" not in never
    dropped = classify(calls(path, [-1, 1, 1], [0, 0.05, 0.0]), success=False, steps=120, max_steps=200)
    assert dropped["outcome"] == "dropped" and dropped["lift_cm"] == 5.0
    slow = classify(calls(path, [-1, 1, 1], [0, 0.0, 0.02]), success=False, steps=200, max_steps=200)
    assert slow["outcome"] == "slow"
    ok = classify(calls(path, [-1, 1, 1], [0, 0.0, 0.05]), success=True, steps=90, max_steps=200)
    assert ok["outcome"] == "success"


def test_the_follow_slope_tells_a_blind_policy_from_one_that_sees() -> None:
    objects = [[-2.0, 1.0], [0.0, -1.0], [2.0, 2.0], [1.0, 0.0]]
    seeing = [{"object_xy_cm": o, "close_eef_xy_cm": [o[0] + 0.1, o[1] - 0.1]} for o in objects]
    blind = [{"object_xy_cm": o, "close_eef_xy_cm": [0.5, -0.5]} for o in objects]
    assert follow_slopes(seeing) == [1.0, 1.0]
    assert follow_slopes(blind) == [0.0, 0.0]
    assert follow_slopes(seeing[:2]) is None  # too few closes to fit
