"""LIBERO's FWT, NBT and AUC against a worked example by hand (docs in sdp/continual_metrics.py)."""

from __future__ import annotations

import pytest

from sdp.continual_metrics import TaskSeries, clamp_best, continual_metrics


def test_best_point_clamp() -> None:
    assert clamp_best([0.0, 0.6, 0.4, 0.5]) == [0.0, 0.6, 0.6, 0.6]  # from the first max on
    assert clamp_best([0.2, 0.5, 0.5, 0.1]) == [0.2, 0.5, 0.5, 0.5]
    assert clamp_best([0.3]) == [0.3]
    assert clamp_best([]) == []


def test_three_tasks_by_hand() -> None:
    """A: a curve that peaked before its end, two later stages. B: no curve, one later stage measured,
    one not. C: the last task (no later stage)."""
    got = continual_metrics(
        [
            TaskSeries("A", curve=[0.0, 0.6, 0.4, 0.5], own=0.5, later=[0.5, 0.3]),
            TaskSeries("B", curve=[], own=0.8, later=[None, 0.7]),
            TaskSeries("C", curve=[0.2, 1.0], own=1.0, later=[]),
        ]
    )
    a, b, c = got.tasks
    # A: clamped curve [0, .6, .6, .6]; best .6; own .5
    assert a.fwt == pytest.approx(1.8 / 4)
    assert a.nbt == pytest.approx(((0.5 - 0.5) + (0.5 - 0.3)) / 2)  # 0.1
    assert a.nbt_libero == pytest.approx(((0.6 - 0.5) + (0.6 - 0.3)) / 2)  # 0.2
    assert a.auc == pytest.approx((0.45 + 0.5 + 0.3) / 3)
    assert (a.best, a.own, a.later_measured, a.later_stages) == (0.6, 0.5, 2, 2)
    # B: no curve -> FWT, LIBERO's NBT and AUC are missing, not 0; NBT over the one measured stage
    assert b.fwt is None and b.nbt_libero is None and b.auc is None
    assert b.nbt == pytest.approx(0.8 - 0.7)
    assert (b.later_measured, b.later_stages) == (1, 2)
    # C: the last task: no NBT; AUC = FWT
    assert c.fwt == pytest.approx(0.6) and c.auc == pytest.approx(0.6)
    assert c.nbt is None and c.nbt_libero is None
    # means over the tasks that have a value
    assert got.means["fwt"] == pytest.approx((0.45 + 0.6) / 2) and got.counts["fwt"] == 2
    assert got.means["nbt"] == pytest.approx((0.1 + 0.1) / 2) and got.counts["nbt"] == 2
    assert got.means["nbt_libero"] == pytest.approx(0.2) and got.counts["nbt_libero"] == 1
    assert got.means["auc"] == pytest.approx(((0.45 + 0.5 + 0.3) / 3 + 0.6) / 2)  # B has none


def test_registered_point_against_the_peak() -> None:
    """The two NBTs differ only when the curve peaked before the registered point."""
    flat = continual_metrics([TaskSeries("A", curve=[0.1, 0.9], own=0.9, later=[0.9])]).tasks[0]
    assert flat.nbt == 0.0 and flat.nbt_libero == 0.0
    peaked = continual_metrics([TaskSeries("A", curve=[0.1, 0.9, 0.7], own=0.7, later=[0.7])]).tasks[0]
    assert peaked.nbt == 0.0 and peaked.nbt_libero == pytest.approx(0.2)


def test_nothing_measured() -> None:
    got = continual_metrics([TaskSeries("A", later=[None]), TaskSeries("B")])
    assert all(getattr(t, k) is None for t in got.tasks for k in ("fwt", "nbt", "nbt_libero", "auc"))
    assert got.means == dict.fromkeys(("fwt", "nbt", "nbt_libero", "auc")) and set(got.counts.values()) == {0}
