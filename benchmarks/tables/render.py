"""docs/results.md from the harness state: every number with its episode count and 95% interval."""

from __future__ import annotations

from typing import Any

from benchmarks.tables.state import State
from sdp.continual_metrics import TaskSeries, continual_metrics

CHAIN = ["lift", "can", "square"]


def cell(r: dict[str, Any] | None) -> str:
    if not r:
        return "—"
    lo, hi = r["ci95"]
    return f"{r['success_rate']:.2f} [{lo:.2f}, {hi:.2f}] n={r['n_episodes']}"


def fmt_params(n: int | None) -> str:
    if n is None:
        return "—"
    return f"{n / 1e6:.2f}M" if n >= 1e5 else f"{n:,}"


def table_a(st: State) -> list[str]:
    head = ["Method"] + [f"S{i + 1}: {t}" for i in range(3) for t in CHAIN[: i + 1]] + ["AP S1 / S2 / S3"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row, label in (("sdp", "SDP (continual, service jobs)"), ("fft", "FFT (fine-tune all, in-library)")):
        cells = [label]
        aps = []
        for i in range(3):
            for t in CHAIN[: i + 1]:
                cells.append(cell(st.get(f"A/{row}/s{i + 1}/eval/{t}")))
            tr = st.get(f"A/{row}/s{i + 1}/train") or {}
            aps.append(fmt_params(((tr.get("params") or {}).get(CHAIN[i]) or {}).get("active")))
        cells.append(" / ".join(aps))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def metrics_a(st: State) -> list[str]:
    """LIBERO's FWT, NBT (against the registered version, and LIBERO's against the curve's best) and
    AUC for Table A's rows, computed by the service's own code (sdp.continual_metrics) from the same
    cells and from each stage's curve (missing where a stage recorded none)."""
    lines = [
        "| Method | Task | FWT | NBT | NBT (LIBERO) | AUC |",
        "|---|---|---|---|---|---|",
    ]
    for row, label in (("sdp", "SDP"), ("fft", "FFT")):
        series = []
        for k, task in enumerate(CHAIN):
            own = st.get(f"A/{row}/s{k + 1}/eval/{task}")
            later = [st.get(f"A/{row}/s{i + 1}/eval/{task}") for i in range(k + 1, len(CHAIN))]
            tr = st.get(f"A/{row}/s{k + 1}/train") or {}
            series.append(
                TaskSeries(
                    task,
                    curve=[p["success_rate"] for p in tr.get("curve") or []],
                    own=own["success_rate"] if own else None,
                    later=[c["success_rate"] if c else None for c in later],
                )
            )
        got = continual_metrics(series)
        for t in got.tasks:
            lines.append(
                f"| {label} | {t.task} | {_num(t.fwt)} | {_num(t.nbt)} | {_num(t.nbt_libero)} | {_num(t.auc)} |"
            )
        mm = got.means
        lines.append(
            f"| **{label}** | **mean** | {_num(mm['fwt'])} | {_num(mm['nbt'])} | {_num(mm['nbt_libero'])} | {_num(mm['auc'])} |"
        )
    return lines


def _num(x: float | None) -> str:
    return "—" if x is None else f"{x:.2f}"


def table_b(st: State) -> list[str]:
    lines = [
        "| Method | Trainable params | Total params | Share | Success (stack) |",
        "|---|---|---|---|---|",
    ]
    for row, label in (
        ("transfer", "Router-only transfer (lift+can experts)"),
        ("scratch", "Same model from scratch"),
    ):
        tr = st.get(f"B/{row}/train") or {}
        p = (tr.get("params") or {}).get("stack") or {}
        share = f"{p['trainable'] / p['total']:.3%}" if p else "—"
        lines.append(
            f"| {label} | {fmt_params(p.get('trainable'))} | {fmt_params(p.get('total'))} | {share} | "
            f"{cell(st.get(f'B/{row}/eval/stack'))} |"
        )
    return lines


def table_c(st: State) -> list[str]:
    tasks = ["lift", "can", "square", "stack"]
    lines = [
        "| Method | TP | AP | " + " | ".join(tasks) + " | Avg |",
        "|---|---|---|" + "---|" * (len(tasks) + 1),
    ]
    for row, label in (("sdp", "SDP (task routers, MI loss)"), ("tcd", "TCD (dense, task token)")):
        tr = st.get(f"C/{row}/train") or {}
        p = (tr.get("params") or {}).get("lift") or {}
        evals = [st.get(f"C/{row}/eval/{t}") for t in tasks]
        done = [e for e in evals if e]
        avg = f"{sum(e['success_rate'] for e in done) / len(done):.2f}" if len(done) == len(tasks) else "—"
        lines.append(
            f"| {label} | {fmt_params(p.get('total'))} | {fmt_params(p.get('active'))} | "
            + " | ".join(cell(e) for e in evals)
            + f" | {avg} |"
        )
    return lines


def ablation(st: State) -> list[str]:
    lines = ["| Method | S2: can (new task) | S3: square (new task) |", "|---|---|---|"]
    for row, label in (("sdp", "SDP with MI loss"), ("nomi", "SDP without MI loss")):
        src = "A/sdp" if row == "sdp" else "ablation/nomi"
        lines.append(
            f"| {label} | {cell(st.get(f'{src}/s2/eval/can'))} | {cell(st.get(f'{src}/s3/eval/square'))} |"
        )
    return lines


def forgetting(st: State) -> list[str]:
    """Per row of Table A: each earlier task's later evaluations against its evaluation when learned,
    episode by episode (same seeds, so an unchanged policy gives the same outcomes)."""
    lines = []
    for row, label in (("sdp", "SDP"), ("fft", "FFT")):
        for j, task in enumerate(CHAIN):
            first = st.get(f"A/{row}/s{j + 1}/eval/{task}")
            for i in range(j + 1, 3):
                later = st.get(f"A/{row}/s{i + 1}/eval/{task}")
                if not first or not later:
                    continue
                a, b = first.get("episode_success"), later.get("episode_success")
                if not a or not b:
                    verdict = "per-episode outcomes not recorded"
                else:
                    same = sum(x == y for x, y in zip(a, b))
                    verdict = "identical" if a == b else f"{same}/{len(a)} episodes with the same outcome"
                lines.append(
                    f"- {label}, {task} after stage {i + 1} vs when learned (stage {j + 1}): "
                    f"{first['success_rate']:.2f} → {later['success_rate']:.2f}, {verdict}"
                )
    return lines or ["- (no earlier-task evaluations yet)"]


def wall_times(st: State) -> list[str]:
    lines = ["| Unit | Wall | Detail |", "|---|---|---|"]
    for key, u in st.data["units"].items():
        detail = ""
        if "train" in u and isinstance(u["train"], dict):
            t = u["train"]
            detail = f"{u.get('steps', '?')} steps, {t.get('samples_per_s', 0):,.0f} samples/s"
        elif "n_episodes" in u:
            detail = f"{u['n_episodes']} episodes, mean {u.get('mean_steps', 0):.0f} env steps"
        elif "kept" in u:
            detail = f"kept {u['kept']} of {u['attempted']} demos"
        elif "steps" in u:
            detail = f"{u['steps']} steps"
        lines.append(f"| {key} | {u.get('wall_s', 0) / 60:.1f} min | {detail} |")
    return lines


def render(st: State, meta: dict[str, Any]) -> str:
    out = [
        "# The paper's tables at CPU scale",
        "",
        "Generated by `benchmarks/paper_tables.py`; every cell is a success rate with its Wilson 95% interval",
        "and episode count. State observations (robomimic low-dim keys), scripted demonstrations, robosuite",
        "1.5.2 rollouts with evaluation seeds disjoint from the demonstrations'.",
        "",
        "The transfer study (what makes router-only transfer learn, one cause at a time, and the default",
        "can stage) is in [transfer_study.md](transfer_study.md), from `benchmarks/transfer_study.py`.",
        "",
        f"- Command: `{meta.get('command', '')}`",
        f"- Machine: {meta.get('machine', '')}",
        f"- Versions: {meta.get('versions', '')}",
        f"- Settings: {meta.get('settings', '')}",
        f"- Wall time of the recorded units: {meta.get('wall', '')}",
        "",
        "## Table A: continual learning (paper Table 3 form)",
        "",
        "Stages lift → can → square. After each stage, every task seen so far is evaluated.",
        "",
        *table_a(st),
        "",
        "Continual-learning metrics (LIBERO's definitions, docs/continual_metrics.md), from the cells above and",
        "each stage's success curve; — where a stage recorded no curve (FWT and AUC need one):",
        "",
        *metrics_a(st),
        "",
        "Earlier tasks, episode by episode (the evaluation seeds are the same in every cell):",
        "",
        *forgetting(st),
        "",
        "## Table B: router-only transfer (paper Table 4 form)",
        "",
        *table_b(st),
        "",
        "## Table C: multitask (paper Table 1 form)",
        "",
        *table_c(st),
        "",
        "## Ablation: the MI loss in the continual chain (paper Fig. 4 form)",
        "",
        *ablation(st),
        "",
    ]
    from benchmarks.tables.speed import speed_section
    from benchmarks.tables.transfer import transfer_section  # these use cell() from here
    from benchmarks.tables.vision import vision_section

    out += transfer_section()
    out += vision_section()
    out += speed_section()
    notes = meta.get("notes") or []
    if notes:
        out += ["## Notes", "", *[f"- {n}" for n in notes], ""]
    out += ["## Wall times", "", *wall_times(st), ""]
    return "\n".join(out)
