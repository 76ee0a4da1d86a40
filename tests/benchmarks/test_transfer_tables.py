"""docs/results.md's transfer sections (benchmarks/tables/transfer.py), from a study JSON."""

from __future__ import annotations

import json
from pathlib import Path

from benchmarks.tables.transfer import transfer_section


def _unit(name: str, stage: str, steps: int, k: int, train: dict | None = None, parent: str | None = None):
    final = {"success_rate": k / 50, "ci95": [0.1, 0.9], "n_episodes": 50, "successes": k}
    return {
        "unit": {
            "name": name,
            "stage": stage,
            "parent": parent,
            "steps": steps,
            "why": "w",
            "train": train or {},
        },
        "final": final,
        "curve": [{"step": steps, **final}],
        "train": {
            "params": {"trainable": 50 if stage == "transfer" else 4000, "total": 4000},
            "wall_s": 60.0 if stage == "transfer" else 100.0,
            "samples_per_s": 500.0,
            "final_loss": 0.05,
            "val_history": [[steps, {name: 0.06}]],
        },
        "mi": {"frequency": [0.693, 0.5]},
    }


def test_table_b_pairs_transfer_with_scratch_and_pools_the_mi_arms(tmp_path: Path) -> None:
    units = {
        "bread/d0-t8": _unit("bread/d0-t8", "transfer", 1000, 40, {"transfer_lr": 3e-3}, "can/chain-lr3"),
        "bread/scratch-lr3": _unit("bread/scratch-lr3", "base", 1000, 30, {"lr": 3e-3}),
        "stack/d0-t8": _unit("stack/d0-t8", "transfer", 1000, 20, {"transfer_lr": 3e-3}, "can/chain-lr3"),
        "mi/on-s1": _unit("mi/on-s1", "continual", 1000, 30),
        "mi/off-s1": _unit("mi/off-s1", "continual", 1000, 20),
        "mi/on-s2": _unit("mi/on-s2", "continual", 1000, 20),
    }
    path = tmp_path / "study.json"
    path.write_text(json.dumps({"units": units}))
    md = "\n".join(transfer_section(path, tmp_path / "absent.json"))
    rows = [ln for ln in md.splitlines() if ln.startswith(("| bread | ", "| stack | "))]
    # bread has its scratch arm at the same steps and lr; stack's (stack/scratch-lr3) is not recorded
    assert rows == [
        "| bread | can/chain-lr3 | 1000 | `bread/d0-t8` (0.003) | 50 (1.25%) | 0.80 [0.10, 0.90] n=50 | "
        "`bread/scratch-lr3` (0.003) | 0.60 [0.10, 0.90] n=50 | 0.60 |"
    ]
    assert "| pooled | on | 0.50 [" in md and "n=100 |" in md  # 30 + 20 of 100
    assert "| pooled | off | 0.40 [" in md
    assert "| 1 | on | 0.60 [0.10, 0.90] n=50 | 0.693, 0.500 |" in md
    assert "| stack/d0-t8 | w | 50 | 1.250% |" in md  # the diagnosis table has every unit
    assert "stage_steps" not in md  # no side-by-side step timing recorded


def test_no_section_without_a_study(tmp_path: Path) -> None:
    assert transfer_section(tmp_path / "none.json") == []


def test_stack_arms_are_pooled_over_seeds_only_when_all_are_recorded(tmp_path: Path) -> None:
    names = {
        "stack/d0-t8-lr1e2": ("transfer", 42),
        "stack/d0-t8-lr1e2-s1": ("transfer", 45),
        "stack/scratch-lr3": ("base", 45),
    }
    units = {n: _unit(n, stage, 1000, k) for n, (stage, k) in names.items()}
    path = tmp_path / "study.json"
    path.write_text(json.dumps({"units": units}))
    assert "pooled over seeds" not in "\n".join(transfer_section(path, tmp_path / "absent.json"))
    units["stack/scratch-lr3-s1"] = _unit("stack/scratch-lr3-s1", "base", 1000, 44)
    path.write_text(json.dumps({"units": units}))
    md = "\n".join(transfer_section(path, tmp_path / "absent.json"))
    line = next(ln for ln in md.splitlines() if "pooled over seeds" in ln)
    assert "transfer 0.87 [0.79, 0.92] n=100, from scratch 0.89 [0.81, 0.94] n=100" in line  # 87/100, 89/100


def test_table_a_at_the_defaults_reads_each_stage_and_its_earlier_tasks(tmp_path: Path) -> None:
    def with_old(rec: dict, **old: int) -> dict:
        rec["old"] = {t: {**rec["final"], "success_rate": k / 50, "successes": k} for t, k in old.items()}
        return rec

    units = {
        "lift/lr3": _unit("lift/lr3", "base", 3000, 50),
        "can/chain-lr3": with_old(_unit("can/chain-lr3", "continual", 3000, 46, parent="lift/lr3"), lift=50),
        "square/chain-lr3-12k": with_old(
            _unit("square/chain-lr3-12k", "continual", 12000, 30, parent="can/chain-lr3"), lift=50, can=46
        ),
        "square/fft-lr3-12k": with_old(
            _unit("square/fft-lr3-12k", "fft", 12000, 35, parent="can/chain-lr3"), lift=0, can=1
        ),
    }
    path = tmp_path / "study.json"
    path.write_text(json.dumps({"units": units}))
    rows = [
        ln for ln in transfer_section(path, tmp_path / "absent.json") if ln.startswith(("| SDP", "| FFT"))
    ]
    assert rows == [
        "| SDP (continual) | 12000 | 1.00 [0.10, 0.90] n=50 | 1.00 [0.10, 0.90] n=50 | 0.92 [0.10, 0.90] n=50 | "
        "1.00 [0.10, 0.90] n=50 | 0.92 [0.10, 0.90] n=50 | 0.60 [0.10, 0.90] n=50 |",
        "| FFT (fine-tune all) | 12000 | 1.00 [0.10, 0.90] n=50 | 1.00 [0.10, 0.90] n=50 | 0.92 [0.10, 0.90] n=50 | "
        "0.00 [0.10, 0.90] n=50 | 0.02 [0.10, 0.90] n=50 | 0.70 [0.10, 0.90] n=50 |",
    ]
    del units["can/chain-lr3"]  # no chain recorded: no Table A
    path.write_text(json.dumps({"units": units}))
    assert not any("Table A" in ln for ln in transfer_section(path, tmp_path / "absent.json"))
