"""Wall time of one optimizer step per stage kind, on the default model (issue 12, Deliver 2).

A transfer stage trains ~1.5% of the parameters; a base stage (training from scratch) trains all of
them; a continual stage trains its new experts, router and obs encoder. Each is `sdp.pipeline.
run_stage` exactly as a learn job runs it, from a two-task library (base + continual), timed by
`TrainResult.samples_per_s` (validation excluded). The kinds run interleaved in rounds, so machine
noise hits them alike; the table gives the median step time of each and its ratio to the base step.

    python benchmarks/stage_steps.py [--rounds 4] [--steps 8] [--threads 1]
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere

import argparse  # noqa: E402
import copy  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402

import torch  # noqa: E402

from sdp.config import ModelConfig, TrainConfig  # noqa: E402
from sdp.data.synthetic import synthetic_demos  # noqa: E402
from sdp.machine import cpu_model  # noqa: E402
from sdp.pipeline import run_stage  # noqa: E402
from sdp.policy import SparseDiffusionPolicy  # noqa: E402

# row name -> (stage, run_stage keywords): transfer as `mode=transfer` runs it, and with its low-rank
# trunk update (TaskSpec.trunk_rank) off and on, to give that update's cost on its own
KINDS: dict[str, tuple[str, dict[str, int]]] = {
    "base": ("base", {}),
    "continual": ("continual", {}),
    "transfer": ("transfer", {}),
    "transfer, trunk_rank 0": ("transfer", {"trunk_rank": 0}),
    "transfer, trunk_rank 2": ("transfer", {"trunk_rank": 2}),
}


def library(batch: int) -> SparseDiffusionPolicy:
    """A base task and a continual one, one step each: the structure is what matters here."""
    pol = SparseDiffusionPolicy(ModelConfig())
    cfg = TrainConfig(steps=1, batch_size=batch, val_fraction=0.0, val_every=0)
    run_stage(pol, "base", {"a": synthetic_demos(0, 40, 60)}, cfg)
    run_stage(pol, "continual", {"b": synthetic_demos(1, 40, 60)}, cfg)
    return pol


def one(lib: SparseDiffusionPolicy, kind: str, steps: int, batch: int) -> tuple[float, dict[str, int]]:
    """(seconds per step, the stage's parameter counts) of `kind` for the task "new"."""
    stage, opts = KINDS[kind]
    pol = SparseDiffusionPolicy(ModelConfig()) if stage == "base" else copy.deepcopy(lib)
    cfg = TrainConfig(steps=steps, batch_size=batch, val_fraction=0.0, val_every=0, warmup_steps=1)
    res = run_stage(pol, stage, {"new": synthetic_demos(2, 40, 60)}, cfg, **opts)  # type: ignore[arg-type]
    return batch / res.train.samples_per_s, pol.param_counts("new")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--steps", type=int, default=8, help="optimizer steps per stage kind per round")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    lib = library(args.batch)
    for kind in KINDS:  # warm up every path once
        one(lib, kind, 2, args.batch)
    times: dict[str, list[float]] = {k: [] for k in KINDS}
    params: dict[str, dict[str, int]] = {}
    for r in range(args.rounds):
        for kind in KINDS:
            t, params[kind] = one(lib, kind, args.steps, args.batch)
            times[kind].append(t)
        print(
            f"round {r + 1}/{args.rounds}: " + ", ".join(f"{k} {times[k][-1]:.3f} s" for k in KINDS),
            flush=True,
        )
    base = statistics.median(times["base"])
    print(
        f"\n{cpu_model()}, torch threads {args.threads}, batch {args.batch}, "
        f"median of {args.rounds} rounds x {args.steps} steps\n"
    )
    print("| stage | trainable | share | s / step | ÷ base step |\n|---|---|---|---|---|")
    rows = []
    for kind in KINDS:
        t, p = statistics.median(times[kind]), params[kind]
        rows.append({"stage": kind, "s_per_step": t, "over_base": t / base, "rounds_s": times[kind], **p})
        print(
            f"| {kind} | {p['trainable']:,} | {100 * p['trainable'] / p['total']:.2f}% | {t:.3f} | {t / base:.2f} |"
        )
    ratio = statistics.median(times["transfer"]) / base
    print(f"\ntransfer step ÷ base step: {ratio:.2f} (goal <= 0.7)")
    update = statistics.median(times["transfer, trunk_rank 2"]) / statistics.median(
        times["transfer, trunk_rank 0"]
    )
    print(f"transfer with a rank-2 trunk update ÷ without: {update:.2f}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "stage_steps.json").write_text(
        json.dumps(
            {
                "benchmark": "stage_steps",
                "cpu_model": cpu_model(),
                "torch": torch.__version__,
                "threads": args.threads,
                "batch": args.batch,
                "rounds": args.rounds,
                "steps": args.steps,
                "rows": rows,
                "transfer_over_base": ratio,
                "trunk_rank2_over_rank0": update,
                "goal": "transfer_over_base <= 0.7",
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
