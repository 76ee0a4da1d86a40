"""docs/results.md's transfer sections, from benchmarks/transfer_study.py's JSON (issue 12): Table B
with the current transfer design against scratch, the MI study, and the diagnosis table (every unit)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from benchmarks.tables.render import cell
from sdp.sim.stats import wilson_interval

RESULTS_DIR = Path(__file__).resolve().parents[1] / "results"
RESULTS = RESULTS_DIR / "transfer_study.json"
STAGE_STEPS = RESULTS_DIR / "stage_steps.json"

# (target, transfer unit, from-scratch unit at the same steps): Table B's rows, where both are recorded
PAIRS = [
    ("stack", "stack/dlib-t8-lr3", "stack/scratch-lr3"),
    ("stack", "stack/dlib-t8-lr3", "stack/scratch"),
    ("stack", "stack/d0-t8", "stack/scratch-lr3"),
    ("stack", "stack/d0-t8-lr1e2", "stack/scratch-lr3"),  # transfer_lr 1e-2: the default since session 7
    ("stack", "stack/d0-t8-lr3e2", "stack/scratch-lr3"),
    ("stack", "stack/d0-t8-lr1e2-s1", "stack/scratch-lr3-s1"),  # session 10: seed 1, the library retrained
    ("stack", "stack/d0-t8-lr1e2-2k", "stack/scratch-lr3-2k"),
    ("stack", "stack/sq-t8-lr1e2", "stack/scratch-lr3"),  # session 11: the lift + can + square library
    ("stack", "stack/sq-t8-lr1e2-s1", "stack/scratch-lr3-s1"),
    ("stack", "stack/mt-t8-lr1e2", "stack/scratch-lr3"),  # session 13: the multitask base mt-lr3
    ("stack", "stack/mt-t8-lr1e2-s1", "stack/scratch-lr3-s1"),
    ("stack", "stack/d0-t8-tr2", "stack/scratch-lr3"),  # session 15: + a rank-2 trunk update
    ("stack", "stack/d0-t8-tr2-s1", "stack/scratch-lr3-s1"),
    ("stack", "stack/d0-t8-tr0", "stack/scratch-lr3"),  # the same library, no trunk update
    ("stack", "stack/d0-t8-tr0-s1", "stack/scratch-lr3-s1"),
    ("bread", "bread/dlib-t8-2k", "bread/scratch-2k"),
    ("bread", "bread/d0-t8", "bread/scratch-lr3"),
    ("bread", "bread/d0-t8-lr1e2", "bread/scratch-lr3"),
    ("bread", "bread/d0-t8-2k", "bread/scratch-lr3-2k"),
    ("bread", "bread/d0-t8-tr2", "bread/scratch-lr3"),
    ("bread", "bread/d0-t8-tr0", "bread/scratch-lr3"),
]


# (target, steps, transfer units, scratch units): both arms pooled over their seeds, where all are recorded
POOLED = [
    (
        "stack",
        1000,
        ["stack/d0-t8-lr1e2", "stack/d0-t8-lr1e2-s1"],
        ["stack/scratch-lr3", "stack/scratch-lr3-s1"],
    ),
    (
        "stack",
        1000,
        ["stack/sq-t8-lr1e2", "stack/sq-t8-lr1e2-s1"],
        ["stack/scratch-lr3", "stack/scratch-lr3-s1"],
    ),
    (
        "stack",
        1000,
        ["stack/mt-t8-lr1e2", "stack/mt-t8-lr1e2-s1"],
        ["stack/scratch-lr3", "stack/scratch-lr3-s1"],
    ),
    (
        "stack",
        1000,
        ["stack/d0-t8-tr2", "stack/d0-t8-tr2-s1"],
        ["stack/scratch-lr3", "stack/scratch-lr3-s1"],
    ),
    (
        "stack",
        1000,
        ["stack/d0-t8-tr0", "stack/d0-t8-tr0-s1"],
        ["stack/scratch-lr3", "stack/scratch-lr3-s1"],
    ),
]

# Table A at the defaults: the study's lr-3e-3 chain, lift -> can -> square, and FFT's square arm
# (everything fine-tuned from the same stage-2 policy), one row per recorded length of the square stage
CHAIN = ("lift/lr3", "can/chain-lr3")
SQUARE_ARMS = [
    ("SDP (continual)", "square/chain-lr3-6k"),
    ("FFT (fine-tune all)", "square/fft-lr3-6k"),
    ("SDP (continual)", "square/chain-lr3-12k"),
    ("FFT (fine-tune all)", "square/fft-lr3-12k"),
    # session 13: square's stage with 8 new experts per layer, norm adapters and an obs MLP of its own
    ("SDP (continual, 8 new experts + adapters)", "square/chain-x8-ad-12k"),
    # session 14: the same with square's own copy of the trunk's dense path (TaskTrunk, own_trunk)
    ("SDP (continual, 8 new experts + adapters + own trunk)", "square/chain-x8-ad-tr-12k"),
]


def pooled_cell(recs: list[dict[str, Any]]) -> str:
    """Successes over every recorded final evaluation of `recs`, with its Wilson interval."""
    k = sum(r["final"]["successes"] for r in recs)
    n = sum(r["final"]["n_episodes"] for r in recs)
    lo, hi = wilson_interval(k, n)
    return f"{k / n:.2f} [{lo:.2f}, {hi:.2f}] n={n}"


def pooled_lines(units: dict[str, Any]) -> list[str]:
    out = []
    for target, steps, tus, sus in POOLED:
        t = [units[u] for u in tus if "final" in units.get(u, {})]
        sc = [units[u] for u in sus if "final" in units.get(u, {})]
        if len(t) == len(tus) and len(sc) == len(sus):
            out.append(
                f"- {target} at {steps} steps, pooled over seeds 0 and 1 ({', '.join(tus)} against "
                f"{', '.join(sus)}): transfer {pooled_cell(t)}, from scratch {pooled_cell(sc)}."
            )
    return out


def _lr(rec: dict[str, Any]) -> float:
    """The peak lr the unit trained at: recorded by the study since session 7; before, the unit's
    overrides over the default of the time (1e-3)."""
    if "lr" in (rec.get("train") or {}):
        return float(rec["train"]["lr"])
    train = rec["unit"].get("train") or {}
    lr = train.get("lr", 1e-3)
    return float(train.get("transfer_lr", lr)) if rec["unit"]["stage"] == "transfer" else float(lr)


def _share(rec: dict[str, Any]) -> str:
    p = (rec.get("train") or {}).get("params")
    return f"{p['trainable']:,} ({100 * p['trainable'] / p['total']:.2f}%)" if p else "—"


def _wall(rec: dict[str, Any]) -> float | None:
    return (rec.get("train") or {}).get("wall_s")


def table_a(units: dict[str, Any]) -> list[str]:
    """Table A's rows at the defaults, for each square arm recorded on top of the recorded chain."""
    lift, can = (units.get(u, {}) for u in CHAIN)
    if "final" not in lift or "final" not in can:
        return []
    lines = [
        "| Method | Square steps | S1: lift | S2: lift | S2: can | S3: lift | S3: can | S3: square |",
        "|---|---|---|---|---|---|---|---|",
    ]
    s2_lift = can.get("old", {}).get("lift")
    for method, name in SQUARE_ARMS:
        sq = units.get(name, {})
        if "final" not in sq:
            continue
        old = sq.get("old", {})
        cells = [lift["final"], s2_lift, can["final"], old.get("lift"), old.get("can"), sq["final"]]
        row = " | ".join(cell(c) for c in cells)
        lines.append(f"| {method} | {sq['unit']['steps']} | {row} |")
    return lines if len(lines) > 2 else []


def table_b(units: dict[str, Any]) -> list[str]:
    lines = [
        "| Target | Library | Steps | Transfer (lr) | Trainable | Transfer success | From scratch (lr) | "
        "Scratch success | Train wall, transfer ÷ scratch |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for target, tu, su in PAIRS:
        t, s = units.get(tu), units.get(su)
        if not (t and s and "final" in t and "final" in s):
            continue
        wt, ws = _wall(t), _wall(s)
        ratio = f"{wt / ws:.2f}" if wt and ws else "—"
        lines.append(
            f"| {target} | {t['unit']['parent']} | {t['unit']['steps']} | `{tu}` ({_lr(t):g}) | {_share(t)} | "
            f"{cell(t['final'])} | `{su}` ({_lr(s):g}) | {cell(s['final'])} | {ratio} |"
        )
    return lines


def mi_table(units: dict[str, Any]) -> list[str]:
    lines = [
        "| Seed | MI loss | Success (can) | I(T; E) per layer, top-K counts (nats) |",
        "|---|---|---|---|",
    ]
    pooled: dict[str, list[int]] = {"on": [0, 0], "off": [0, 0]}
    for name, rec in units.items():
        if not name.startswith("mi/") or "final" not in rec:
            continue
        arm, seed = name[3:].split("-s")
        f = rec["final"]
        pooled[arm][0] += f["successes"]
        pooled[arm][1] += f["n_episodes"]
        mi = ", ".join(f"{x:.3f}" for x in (rec.get("mi") or {}).get("frequency", []))
        lines.append(f"| {seed} | {arm} | {cell(f)} | {mi} |")
    for arm, (k, n) in pooled.items():
        if n:
            lo, hi = wilson_interval(k, n)
            lines.append(f"| pooled | {arm} | {k / n:.2f} [{lo:.2f}, {hi:.2f}] n={n} | |")
    return lines


def table(state: dict[str, Any]) -> str:
    """Markdown: one row per recorded unit, then the success curves and the earlier tasks' checks."""
    rows = [
        "| Unit | What varies | Trainable | Share | Train wall | Final loss | Best val loss (step) | Success |",
        "|---|---|---|---|---|---|---|---|",
    ]
    curves, old, mis = [], [], []
    for name, rec in state.items():
        if "final" not in rec:
            continue
        if "train" not in rec:  # adopted from a registry's bundles (--adopt): nothing trained here
            why = f"{rec['unit']['why']} (adopted)"
            rows.append(f"| {name} | {why} | - | - | - | - | - | {cell(rec['final'])} |")
            old += [f"- {t} after {name}: {cell(r)}" for t, r in rec.get("old", {}).items()]
            continue
        p, tr = rec["train"]["params"], rec["train"]
        vals = [(s, sum(v.values()) / len(v)) for s, v in tr["val_history"] if v]
        best = min(vals, key=lambda x: x[1]) if vals else None
        rows.append(
            f"| {name} | {rec['unit']['why']} | {p['trainable']:,} | {100 * p['trainable'] / p['total']:.3f}% | "
            f"{tr['wall_s'] / 60:.1f} min ({tr['samples_per_s']:.0f}/s) | {tr['final_loss']:.4f} | "
            f"{f'{best[1]:.4f} ({best[0]})' if best else '-'} | {cell(rec['final'])} |"
        )
        if len(rec["curve"]) > 1:
            pts = ", ".join(f"{c['step']}: {cell(c)}" for c in rec["curve"])
            curves.append(f"- {name}: {pts}")
        old += [f"- {t} after {name}: {cell(r)}" for t, r in rec.get("old", {}).items()]
        old += [f"- {t} in {name} (trained with it): {cell(r)}" for t, r in rec.get("also", {}).items()]
        if rec.get("mi"):
            mi = ", ".join(f"{x:.3f}" for x in rec["mi"]["frequency"])
            mis.append(f"- {name}: I(T; E) per layer (top-K counts) {mi} nats")
    out = "\n".join(rows)
    if curves:
        out += "\n\nSuccess during training (EMA weights of that step):\n\n" + "\n".join(curves)
    if old:
        out += "\n\nEarlier tasks after the stage:\n\n" + "\n".join(old)
    if mis:
        out += "\n\nTask-expert mutual information after the stage (all its tasks):\n\n" + "\n".join(mis)
    return out


def transfer_section(path: Path = RESULTS, steps_path: Path = STAGE_STEPS) -> list[str]:
    """Markdown lines for what the study has recorded at `path`, or none without it."""
    if not path.exists():
        return []
    units: dict[str, Any] = json.loads(path.read_text())["units"]
    out = []
    rows_a = table_a(units)
    if rows_a:
        out += [
            "## Table A at the defaults: square in the continual chain (issue 12, Deliver 3)",
            "",
            "From `benchmarks/transfer_study.py`: lift (`lift/lr3`, 3000 steps) -> can (`can/chain-lr3`,",
            "3000 steps) -> square, every stage at the default lr 3e-3 on 100 default demos per task, 50",
            "episodes per cell on seeds disjoint from the demos'. FFT's arm fine-tunes every parameter on",
            "square from the same stage-2 policy, so its S1 and S2 cells are SDP's. S1 and S2 are the latest",
            "run of the chain; a square stage recorded in an earlier session ran on that session's run of",
            "the same units (a fresh checkout keeps no policies), so its S3 cells are after that chain. The",
            'success curves of the square stages are in the diagnosis section below. "8 new experts +',
            "adapters\" is `--new-experts 8 --adapters` (the paper's bank size, norm adapters, an obs MLP of 256);",
            '"+ own trunk" adds `--own-trunk`: square\'s own copy of the attention, cond_encoder, embeddings',
            "and action projections, started from the shared ones (sdp/denoiser.py, TaskTrunk). Lift and can",
            "keep the shared, frozen trunk, so nothing they do changes.",
            "",
            *rows_a,
            "",
        ]
    out += [
        "## Table B, the transfer study: the current design against training from scratch (issue 12)",
        "",
        "From `benchmarks/transfer_study.py` (in-library stages on the learn jobs' code path, 100 default",
        "scripted demos per task, 50 evaluation episodes on seeds disjoint from the demos'). A transfer",
        "stage trains the new task's routers, its observation encoder (linear + residual MLP, warm-started",
        "from the closest task), its norm adapters, its FFN adapters (r = d/4) and, since session 15, a",
        "rank-2 update of every attention and cond_encoder map with its own action projections",
        "(`trunk_rank`; the `-tr2` units, against `-tr0` without it from the same library); every expert,",
        "shared weight and embedding stays frozen. Both arms of a row train the same steps on the same demos. Train wall",
        "times come from a shared 2-core host (other runs beside them); the per-step ratio measured side by",
        "side is below the table.",
        "",
        *table_b(units),
        "",
    ]
    pooled = pooled_lines(units)
    if pooled:
        out += [*pooled, ""]
    if steps_path.exists():
        s = json.loads(steps_path.read_text())
        rows = {r["stage"]: r for r in s["rows"]}
        out += [
            f"One optimizer step on the default model, side by side in {s['rounds']} rounds (`benchmarks/stage_steps.py`,"
            f" {s['cpu_model']}, {s['threads']} thread{'s' if s['threads'] != 1 else ''}): base {rows['base']['s_per_step']:.3f} s, continual"
            f" {rows['continual']['s_per_step']:.3f} s ({rows['continual']['over_base']:.2f}×), transfer"
            f" {rows['transfer']['s_per_step']:.3f} s (**{s['transfer_over_base']:.2f}×** a base step; goal 0.7)"
            + (
                f"; without its trunk update a transfer step is {rows['transfer, trunk_rank 0']['over_base']:.2f}×,"
                f" so the update costs {s['trunk_rank2_over_rank0']:.2f}× a step."
                if "trunk_rank2_over_rank0" in s
                else "."
            ),
            "",
        ]
    out += [
        "## The MI loss: the continual can stage with and without it (issue 12, Deliver 4)",
        "",
        "After `lift/default`, 1000 steps (early in the stage, where the paper says the term matters), MI",
        "on (γ = 0.01) against off, seeds 1-3. I(T; E) is the task-expert mutual information over lift and",
        "can per layer (ln 2 = 0.693 nats: every expert used by one task only).",
        "",
        *mi_table(units),
        "",
        "## The transfer diagnosis: every unit of the study",
        "",
        "What each unit varies is in `python benchmarks/transfer_study.py --list`; the narrative is in",
        "[transfer_study.md](transfer_study.md).",
        "",
        table(units),
        "",
    ]
    return out
