"""Evaluator throughput: rollouts per second with 2 worker processes vs 1, measured in one run.

    .venv/bin/python benchmarks/rollouts.py [--task can] [--episodes 24] [--workers 2] [--repeats 3]

Drives the scripted demonstrator through `sdp.sim.evaluate.evaluate` (the same callable interface a
learned policy uses). Wall time includes starting the worker processes (spawn, robosuite import, env
build), so the ratio is what a user of `evaluate(workers=N)` gets. The two settings are run in
alternation `--repeats` times, each after waiting (up to `--max-wait` s) for the machine to be idle,
and each setting keeps its best run: this filters out load from other tenants of a shared machine.
The median speed-up of consecutive (serial, parallel) pairs is reported too, as a check on it.
Every run is kept in the JSON with the CPU time the rest of the machine used meanwhile and the
hypervisor's steal time (Linux).
Prints a Markdown table and writes benchmarks/results/rollouts.json.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import resource
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sdp.sim.evaluate import evaluate  # noqa: E402
from sdp.sim.scripted import make_scripted_policy  # noqa: E402

OUT = Path(__file__).resolve().parent / "results" / "rollouts.json"


def _cpu_jiffies() -> tuple[int, int] | None:
    """(busy, steal) jiffies of the whole machine so far, from /proc/stat (Linux only)."""
    try:
        f = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:9]]
    except (OSError, IndexError, ValueError):
        return None
    user, nice, system, _idle, _iowait, irq, softirq, steal = f
    return user + nice + system + irq + softirq, steal


def wait_until_quiet(max_wait_s: float, busy_fraction: float = 0.15, window_s: float = 3.0) -> float:
    """Wait until the machine's CPUs are mostly idle (other tenants' jobs paused); returns seconds waited."""
    t0 = time.perf_counter()
    n_cpu = os.cpu_count() or 1
    hz = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    while time.perf_counter() - t0 < max_wait_s:
        a = _cpu_jiffies()
        time.sleep(window_s)
        b = _cpu_jiffies()
        if a is None or b is None or (b[0] - a[0]) / hz < busy_fraction * n_cpu * window_s:
            break
    return time.perf_counter() - t0


def _cpu_seconds() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)  # joined worker processes
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def run_once(task: str, episodes: int, workers: int, seed: int) -> dict:
    factory = functools.partial(make_scripted_policy, task)
    jif0, cpu0 = _cpu_jiffies(), _cpu_seconds()
    res = evaluate(policy_factory=factory, task=task, episodes=episodes, seed=seed, workers=workers)
    jif1, cpu1 = _cpu_jiffies(), _cpu_seconds()
    steps = sum(e.steps for e in res.episodes)
    hz = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    busy = steal = None
    if jif0 is not None and jif1 is not None:
        busy, steal = (jif1[0] - jif0[0]) / hz, (jif1[1] - jif0[1]) / hz
    return {
        "workers": workers,
        "episodes": res.n_episodes,
        "successes": res.successes,
        "steps": steps,
        "wall_time_s": res.wall_time,
        "rollouts_per_s": res.n_episodes / res.wall_time,
        "steps_per_s": steps / res.wall_time,
        "cpu_s": cpu1 - cpu0,  # this benchmark's own CPU time, workers included
        # CPU time the rest of the machine used meanwhile (other tenants), and hypervisor steal
        "others_cpu_s": None if busy is None else max(0.0, busy - (cpu1 - cpu0)),
        "steal_s": steal,
        "signature": [(e.seed, e.success, e.steps) for e in res.episodes],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="can")
    ap.add_argument("--episodes", type=int, default=24)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--max-wait", type=float, default=180.0, help="seconds to wait for an idle machine before each run"
    )
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()

    runs = []
    for _ in range(args.repeats):
        for workers in (1, args.workers):
            waited = wait_until_quiet(args.max_wait)
            runs.append(run_once(args.task, args.episodes, workers, args.seed))
            runs[-1]["waited_for_quiet_s"] = waited
            r = runs[-1]
            print(
                f"workers={workers}: {r['wall_time_s']:.1f} s, others' CPU {r['others_cpu_s']} s, "
                f"steal {r['steal_s']} s",
                file=sys.stderr,
            )
    best = {
        w: max((r for r in runs if r["workers"] == w), key=lambda r: r["rollouts_per_s"])
        for w in (1, args.workers)
    }
    base, par = best[1], best[args.workers]
    ratio = par["rollouts_per_s"] / base["rollouts_per_s"]
    # each parallel run against the serial run just before it: the two saw the most similar machine
    paired = [b["rollouts_per_s"] / a["rollouts_per_s"] for a, b in zip(runs[::2], runs[1::2], strict=True)]
    paired_median = float(statistics.median(paired))
    same = all(r["signature"] == runs[0]["signature"] for r in runs)
    print(f"task {args.task}, {args.episodes} episodes, {os.cpu_count()} CPUs, best of {args.repeats}")
    print()
    head = "| workers | episodes | env steps | wall time (s) | rollouts/s | steps/s | others' CPU (s) | steal (s) |"
    print(head)
    print("|---|---|---|---|---|---|---|---|")
    for r in (base, par):
        others = "n/a" if r["others_cpu_s"] is None else f"{r['others_cpu_s']:.1f}"
        steal = "n/a" if r["steal_s"] is None else f"{r['steal_s']:.1f}"
        print(
            f"| {r['workers']} | {r['episodes']} | {r['steps']} | {r['wall_time_s']:.1f} "
            f"| {r['rollouts_per_s']:.3f} | {r['steps_per_s']:.0f} | {others} | {steal} |"
        )
    print()
    print(
        f"speed-up {args.workers} vs 1 workers, best runs: {ratio:.2f}x (identical episodes in every run: {same})"
    )
    print(f"speed-up of each pair of consecutive runs: {', '.join(f'{x:.2f}x' for x in paired)}")
    print(f"median pair: {paired_median:.2f}x")
    for r in runs:
        r.pop("signature")
    meta = {
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": platform.platform(),
        "cpus": os.cpu_count(),
        "task": args.task,
        "seed": args.seed,
        "repeats": args.repeats,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    result = {
        "meta": meta,
        "best": [base, par],
        "runs": runs,
        "speedup": ratio,
        "speedup_pairs": paired,
        "speedup_pairs_median": paired_median,
        "identical_episodes": same,
    }
    args.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
