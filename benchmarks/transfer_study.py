"""The transfer study (issue 12): what makes router-only transfer learn, measured one cause at a time.

Every unit is an in-library stage on the same code path as the service's learn jobs
(`sdp.pipeline.run_stage`), on 100 scripted demos per task (`sdp demos generate`'s defaults: noise
0.05, jitter 0.5), followed by robosuite evaluations on seeds disjoint from the demos'. A unit can
also evaluate its task at checkpoints during training (the success curve), with the EMA weights of
that step. Units are recorded in a state file as soon as they end, so a rerun resumes.

    python benchmarks/transfer_study.py --list                 # the units and what each varies
    python benchmarks/transfer_study.py lift can               # run units (and their parents) in order
    python benchmarks/transfer_study.py --table                # print the table of what is recorded

Results: benchmarks/results/transfer_study.json (the table docs/results.md quotes).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere

import os  # noqa: E402

# Training shares the cores with evaluation workers (and, on a dev box, other jobs): spinning OpenMP
# threads of two processes on the same cores ran 5-7x slower (see workers/celery_app.py).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from typing import Any  # noqa: E402

import torch  # noqa: E402

from benchmarks.tables import inlib, snapshot  # noqa: E402
from benchmarks.tables.transfer import table  # noqa: E402
from sdp.config import ModelConfig, TrainConfig  # noqa: E402
from sdp.data.robomimic import read_demos, write_demos  # noqa: E402
from sdp.pipeline import adapter_options, run_stage  # noqa: E402
from sdp.policy import SparseDiffusionPolicy  # noqa: E402
from sdp.usage import task_expert_mi  # noqa: E402

DEMO_SEED = {"lift": 0, "can": 1, "square": 2, "stack": 3, "milk": 4, "bread": 5, "cereal": 6}
EVAL_SEED = 100_000  # evaluations: episode_seed(EVAL_SEED, i), disjoint from the demos' seeds
REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Unit:
    """One stage: trained from `parent`'s saved policy (None: an empty policy), then evaluated."""

    name: str
    task: str  # "lift+can": a multitask stage of both (evaluated on each; `final` is the first's)
    stage: str  # base / continual / transfer
    parent: str | None
    steps: int
    why: str
    train: dict[str, Any] = field(default_factory=dict)  # TrainConfig overrides
    stage_opts: dict[str, Any] = field(default_factory=dict)  # run_stage keyword overrides
    model: dict[str, Any] = field(default_factory=dict)  # ModelConfig overrides (base stages only)
    curve_every: int = 0  # evaluate the task every this many steps during training (0: at the end)
    curve_episodes: int = 20  # episodes per point of that curve
    episodes: int = 50  # episodes of the final evaluation
    eval_old: tuple[str, ...] = ()  # earlier tasks to evaluate after this stage too


def _units() -> list[Unit]:
    u = [
        Unit("lift", "lift", "base", None, 2000, "base stage"),
        Unit("can", "can", "continual", "lift", 2000, "continual stage", curve_every=500, eval_old=("lift",)),
        Unit(
            "can/default",
            "can",
            "continual",
            "lift",
            3000,
            "continual stage, TrainConfig defaults",
            eval_old=("lift",),
        ),
        # the paper's transfer library: its base tasks trained together (8 experts, top-2), so the
        # frozen trunk is not one task's alone; 2000 steps per task
        Unit("mt", "lift+can", "base", None, 4000, "multitask base (lift + can together)"),
        # Deliver 0 as the issue states it: lift and then can, both at the TrainConfig defaults
        Unit("lift/default", "lift", "base", None, 3000, "base stage, TrainConfig defaults"),
        Unit(
            "can/chain",
            "can",
            "continual",
            "lift/default",
            3000,
            "continual stage after lift/default, TrainConfig defaults",
            eval_old=("lift",),
        ),
    ]
    steps = 1000  # every arm of a comparison trains the same steps
    # from the multitask library: stack (not in it) and bread (can's nearest sibling: the same bin
    # row, grasped like a cube)
    for task in ("stack", "bread"):
        u.append(
            Unit(f"{task}/mt-t7", task, "transfer", "mt", steps, "default transfer from the multitask base")
        )
    u.append(Unit("bread/scratch", "bread", "base", None, steps, "from scratch, same steps (the bar)"))
    # the MI study (Deliver 4): the continual can stage after lift/default with and without the MI
    # term, 3 seeds each (TrainConfig.seed: new experts' init, batches, noise), 1000 steps: early in
    # the stage, where the paper says the router favours the frozen experts and the MI term pulls it
    # to the new ones (can reaches about 0.65 there, so a difference has room to show)
    for seed in (1, 2, 3):
        for arm, mi in (("on", True), ("off", False)):
            u.append(
                Unit(
                    f"mi/{arm}-s{seed}",
                    "can",
                    "continual",
                    "lift/default",
                    1000,
                    f"continual can, MI {arm}, seed {seed}",
                    train={"seed": seed},
                    stage_opts={"with_mi": mi},
                )
            )
    # bread at twice the steps: does transfer reach 0.6 where it already beat scratch at 1000?
    u.append(
        Unit(
            "bread/mt-t7-2k", "bread", "transfer", "mt", 2 * steps, "default transfer from the multitask base"
        )
    )
    u.append(Unit("bread/scratch-2k", "bread", "base", None, 2 * steps, "from scratch, same steps (the bar)"))
    # from the Deliver-0 chain (lift/default -> can/chain, both 3000 steps)
    for task in ("bread", "stack"):
        u.append(
            Unit(
                f"{task}/chain-t7",
                task,
                "transfer",
                "can/chain",
                steps,
                "default transfer from the default chain",
            )
        )
    # FFN adapters (sdp/denoiser.py, FFNAdapter): bread from the same library as stack's arms, with
    # and without them, and stack's adapter arm at twice the steps
    t7 = {"norm_adapters": True, "encoder_hidden": 64}
    t8 = {**t7, "ffn_adapter": 32}
    u.append(Unit("bread/can-t7", "bread", "transfer", "can", steps, "t7 from can", stage_opts=t7))
    u.append(
        Unit(
            "bread/can-t8-ffn",
            "bread",
            "transfer",
            "can",
            steps,
            "t7 + FFN adapters (r=32) from can",
            stage_opts=t8,
        )
    )
    u.append(
        Unit(
            "stack/t8-ffn-2k",
            "stack",
            "transfer",
            "can",
            2 * steps,
            "t7 + FFN adapters (r=32), twice the steps",
            stage_opts=t8,
        )
    )
    # The library of `make demo`'s registry (lift 2000 -> can 2000 steps, 100 default demos each),
    # adopted from its exported bundles (`--adopt demo-lib=lift.sdp.zip,can.sdp.zip`) instead of
    # trained here; then the default transfer (t7) and t7 + FFN adapters from it, same steps.
    u.append(
        Unit(
            "demo-lib",
            "can",
            "continual",
            "lift",
            2000,
            "make demo's lift -> can registry",
            eval_old=("lift",),
        )
    )
    for task in ("stack", "bread"):
        u.append(
            Unit(f"{task}/dlib-t7", task, "transfer", "demo-lib", steps, "t7 from demo-lib", stage_opts=t7)
        )
        u.append(
            Unit(
                f"{task}/dlib-t8-ffn",
                task,
                "transfer",
                "demo-lib",
                steps,
                "t7 + FFN adapters (r=32) from demo-lib",
                stage_opts=t8,
            )
        )
    u.append(
        Unit(
            "bread/dlib-t8-2k",
            "bread",
            "transfer",
            "demo-lib",
            2 * steps,
            "t8 (r=32) from demo-lib, twice the steps",
            stage_opts=t8,
        )
    )
    u.append(
        Unit("stack/scratch-lr3", "stack", "base", None, steps, "from scratch, lr 3e-3", train={"lr": 3e-3})
    )
    # stack's adapter arm, varied: wider adapters (r=48: 74k trainable, 1.9%), and lr 3e-3
    ffn48 = {**t7, "ffn_adapter": 48}
    u.append(
        Unit(
            "stack/dlib-t9-ffn48",
            "stack",
            "transfer",
            "demo-lib",
            steps,
            "t7 + FFN adapters (r=48)",
            stage_opts=ffn48,
        )
    )
    u.append(
        Unit(
            "stack/dlib-t8-lr3",
            "stack",
            "transfer",
            "demo-lib",
            steps,
            "t8 (r=32) with lr 3e-3",
            train={"lr": 3e-3},
            stage_opts=t8,
        )
    )
    for task in ("stack", "milk"):  # stack: not in the library; milk: can's sibling (same keys, own bin)
        u.append(Unit(f"{task}/scratch", task, "base", None, steps, "from scratch, same steps (the bar)"))
        arms = {
            "t0-today": (
                "transfer as it was: MI on, random encoder",
                {"with_mi": True, "warm_start": False},
                {},
            ),
            "t1-nomi": ("MI off, random encoder", {"warm_start": False}, {}),
            "t2-warm": ("MI off + warm start from the library", {}, {}),
            "t3-mlp": ("t2 + residual MLP encoder (h=64)", {"encoder_hidden": 64}, {}),
            "t4-lr": ("t3 with lr 3e-3", {"encoder_hidden": 64}, {"lr": 3e-3}),
            "t5-mlp256": ("t2 + residual MLP encoder (h=256)", {"encoder_hidden": 256}, {}),
            "t6-norms": ("t2 + norm adapters", {"norm_adapters": True}, {}),
            "t7-norms-mlp": (
                "t2 + norm adapters + MLP encoder (h=64)",
                {"norm_adapters": True, "encoder_hidden": 64},
                {},
            ),
            "t8-ffn": (
                "t7 + FFN adapters (r=32)",
                {"norm_adapters": True, "encoder_hidden": 64, "ffn_adapter": 32},
                {},
            ),
        }
        for arm, (why, opts, train) in arms.items():
            u.append(Unit(f"{task}/{arm}", task, "transfer", "can", steps, why, train=train, stage_opts=opts))
    # Deliver 0's lead (session 7): the same chain as lift/default -> can/chain, with every stage at lr
    # 3e-3 (stack from scratch went 0.68 -> 0.90 at 1000 steps with it)
    # every 500 steps a 20-episode point: how few steps `make demo` could train at this lr
    u.append(
        Unit(
            "lift/lr3",
            "lift",
            "base",
            None,
            3000,
            "base stage, defaults but lr 3e-3",
            train={"lr": 3e-3},
            curve_every=500,
        )
    )
    u.append(
        Unit(
            "can/chain-lr3",
            "can",
            "continual",
            "lift/lr3",
            3000,
            "continual stage after lift/lr3, defaults but lr 3e-3",
            train={"lr": 3e-3},
            curve_every=500,
            eval_old=("lift",),
        )
    )
    # From that library (the lr-3e-3 chain), transfer as `mode=transfer` runs it now (t8, transfer_lr
    # 3e-3, named here because the pins below would turn them off), against scratch at the same lr
    now = {"train": {"transfer_lr": 3e-3}, "stage_opts": {**t8}}
    for task in ("stack", "bread"):
        u.append(
            Unit(f"{task}/d0-t8", task, "transfer", "can/chain-lr3", steps, "t8 from can/chain-lr3", **now)
        )
    u.append(
        Unit(
            "bread/d0-t8-2k", "bread", "transfer", "can/chain-lr3", 2 * steps, "t8 from can/chain-lr3", **now
        )
    )
    # transfer trains 1.5% of the parameters: does it take a higher lr still (as adapter methods do)?
    u.append(
        Unit(
            "stack/d0-t8-lr1e2",
            "stack",
            "transfer",
            "can/chain-lr3",
            steps,
            "t8 from can/chain-lr3, transfer_lr 1e-2",
            train={"transfer_lr": 1e-2},
            stage_opts={**t8},
        )
    )
    for task, lr in (("stack", 3e-2), ("bread", 1e-2)):
        u.append(
            Unit(
                f"{task}/d0-t8-lr{lr:.0e}".replace("-0", ""),
                task,
                "transfer",
                "can/chain-lr3",
                steps,
                f"t8 from can/chain-lr3, transfer_lr {lr:g}",
                train={"transfer_lr": lr},
                stage_opts={**t8},
            )
        )
    u.append(
        Unit("bread/scratch-lr3", "bread", "base", None, steps, "from scratch, lr 3e-3", train={"lr": 3e-3})
    )
    u.append(
        Unit(
            "bread/scratch-lr3-2k",
            "bread",
            "base",
            None,
            2 * steps,
            "from scratch, lr 3e-3",
            train={"lr": 3e-3},
        )
    )
    # session 10: stack's default transfer (t8, transfer_lr 1e-2) missed scratch by 0.06 at 1000 steps
    # (0.84 against 0.90, intervals overlapping): both arms at twice the steps, and both at 1000 steps
    # again with another seed (new parts' init, batches, noise), so that each arm has n = 100 to pool
    for suffix, n_steps, seed, why in (
        ("-2k", 2 * steps, 0, ", twice the steps"),
        ("-s1", steps, 1, ", seed 1"),
    ):
        extra = {"seed": seed} if seed else {}
        u.append(
            Unit(
                f"stack/d0-t8-lr1e2{suffix}",
                "stack",
                "transfer",
                "can/chain-lr3",
                n_steps,
                f"t8 from can/chain-lr3, transfer_lr 1e-2{why}",
                train={"transfer_lr": 1e-2, **extra},
                stage_opts={**t8},
            )
        )
        u.append(
            Unit(
                f"stack/scratch-lr3{suffix}",
                "stack",
                "base",
                None,
                n_steps,
                f"from scratch, lr 3e-3{why}",
                train={"lr": 3e-3, **extra},
            )
        )
    # issue 15's question, asked with state: image lift stalls near 0.5, and the BC-trained camera
    # encoders read the cube's position but not its yaw (benchmarks/vision_locate.py). Does lift need
    # the yaw? The default state lift (1.00 by 1000 steps in lift/lr3's curve) without cube_quat:
    # cube_pos and gripper_to_cube_pos (robosuite's own keys) and the proprioception
    u.append(
        Unit(
            "lift/no-yaw",
            "lift",
            "base",
            None,
            1500,
            "base lift, defaults, observing no cube orientation (cube_pos, gripper_to_cube_pos, proprio)",
            stage_opts={
                "obs_keys": {
                    "lift": [
                        "cube_pos",
                        "gripper_to_cube_pos",
                        "robot0_eef_pos",
                        "robot0_eef_quat",
                        "robot0_gripper_qpos",
                    ]
                }
            },
        )
    )
    # Deliver 3: is square learnable on this CPU at all? Table A's run (lr 1e-3, 3000 steps) left it at
    # 0.02 for SDP and 0.12 for FFT. Square as the continual third stage of the default (lr 3e-3)
    # chain, at twice the default steps, with a 20-episode point every 1500 steps; and the same steps
    # fine-tuning everything from the same library (FFT's arm, here from SDP's stage-2 policy)
    # Session 11: the 6000-step curve was still rising (0.10, 0.20, 0.35 at 1500-4500, 0.34 at 6000),
    # so both arms again at 12,000 steps, a point every 3000.
    for name, stage, n_square, why in (
        (
            "square/chain-lr3-6k",
            "continual",
            6000,
            "continual square after can/chain-lr3, defaults, 6000 steps",
        ),
        ("square/fft-lr3-6k", "fft", 6000, "fine-tune everything on square from can/chain-lr3, 6000 steps"),
        ("square/chain-lr3-12k", "continual", 12000, "continual square after can/chain-lr3, 12,000 steps"),
        (
            "square/fft-lr3-12k",
            "fft",
            12000,
            "fine-tune everything on square from can/chain-lr3, 12,000 steps",
        ),
    ):
        u.append(
            Unit(
                name,
                "square",
                stage,
                "can/chain-lr3",
                n_square,
                why,
                curve_every=n_square // 4,
                eval_old=("lift", "can"),
            )
        )
    # Session 13: at 12,000 steps FFT reached 0.90 and SDP's continual stage 0.60, with a best
    # validation loss of 0.039 against 0.047. What differs is what may change: SDP trains 4 new
    # experts, a router and a linear obs encoder over a trunk frozen after lift (cond_encoder, attention,
    # norms). This arm gives the square stage what the paper's continual stages have and what the task
    # may own without touching older tasks: 8 new experts per layer (the paper's setting; active
    # parameters per token unchanged, top-2), its own LayerNorm scales and shifts (norm adapters), and
    # a residual MLP (Do -> 256 -> d) in its obs encoder, ahead of the frozen cond_encoder.
    u.append(
        Unit(
            "square/chain-x8-ad-12k",
            "square",
            "continual",
            "can/chain-lr3",
            12000,
            "continual square after can/chain-lr3, 8 new experts, norm adapters, obs MLP 256, 12,000 steps",
            stage_opts={"n_new_experts": 8, **adapter_options("continual", True)},
            curve_every=3000,
            eval_old=("lift", "can"),
        )
    )
    # Session 14: the same with the task's own copy of the trunk's dense path (attention,
    # cond_encoder, embeddings, action projections: sdp/denoiser.py, TaskTrunk), started from the
    # shared one: what FFT moves beyond the experts, for square alone (lift and can keep theirs).
    u.append(
        Unit(
            "square/chain-x8-ad-tr-12k",
            "square",
            "continual",
            "can/chain-lr3",
            12000,
            "continual square after can/chain-lr3, 8 new experts, adapters, own trunk copy, 12,000 steps",
            stage_opts={"n_new_experts": 8, "own_trunk": True, **adapter_options("continual", True)},
            curve_every=3000,
            eval_old=("lift", "can"),
        )
    )
    # Deliver 1's "richer library": stack by the default transfer from lift + can + square (the
    # 12,000-step square stage), against the lift + can library's arms above (same seeds, same steps).
    # Session 12: the other "richer library", a multitask base, with today's defaults. `mt` above
    # (lr 1e-3) fed only the old t7 transfer (stack 0.20); mt-lr3 trains lift and can together at the
    # chain's lr 3e-3 for 4000 steps (as `mt`), then stack takes the default transfer from it.
    u.append(
        Unit(
            "mt-lr3",
            "lift+can",
            "base",
            None,
            4000,
            "multitask base (lift + can together), lr 3e-3",
            train={"lr": 3e-3},
        )
    )
    for lib, parent, what in (
        ("sq", "square/chain-lr3-12k", "lift + can + square (square/chain-lr3-12k)"),
        ("mt", "mt-lr3", "the multitask base mt-lr3"),
    ):
        for seed in (0, 1):
            u.append(
                Unit(
                    f"stack/{lib}-t8-lr1e2" + (f"-s{seed}" if seed else ""),
                    "stack",
                    "transfer",
                    parent,
                    steps,
                    f"t8 from {what}, transfer_lr 1e-2, seed {seed}",
                    train={"transfer_lr": 1e-2, **({"seed": seed} if seed else {})},
                    stage_opts={**t8},
                )
            )
    # Session 15: stack's default transfer (t8) was 0.03 under scratch (pooled n=100). Square closed
    # its gap to FFT with its own copy of the attention and cond_encoder (session 14), which is 17% of
    # the model: too much for a transfer. A rank-r update of the same maps (sdp/denoiser.py, TaskTrunk
    # with rank > 0; 8,448 r numbers) fits the 2% ceiling at r = 2: t8 + the update, both seeds.
    # Bread (can's sibling, the other target) with the same update, against bread/d0-t8-lr1e2. The
    # tr0 arms are the same without the update, from the same library (this session's chain), so that
    # the update is measured apart from the library it starts from.
    for rank in (2, 0):
        for task, seed in (("stack", 0), ("stack", 1), ("bread", 0)):
            what = f"t8 + a rank-{rank} trunk update" if rank else "t8, no trunk update"
            u.append(
                Unit(
                    f"{task}/d0-t8-tr{rank}" + (f"-s{seed}" if seed else ""),
                    task,
                    "transfer",
                    "can/chain-lr3",
                    steps,
                    f"{what} from can/chain-lr3, transfer_lr 1e-2, seed {seed}",
                    train={"transfer_lr": 1e-2, **({"seed": seed} if seed else {})},
                    stage_opts={**t8, "trunk_rank": rank},
                )
            )
    # Transfer units that name no FFN adapters were measured before they existed (run_stage's
    # default was none): pinned to none, so that they reproduce now that transfer's default has them.
    # Likewise they trained at `lr` (transfer_lr did not exist): pinned to it.
    for unit in u:
        if unit.stage == "transfer":
            unit.stage_opts.setdefault("ffn_adapter", 0)
            unit.train.setdefault("transfer_lr", unit.train.get("lr", 1e-3))
            unit.stage_opts.setdefault("trunk_rank", 0)  # likewise the low-rank trunk update
    return u


UNITS = {u.name: u for u in _units()}


class Study:
    def __init__(self, work: Path, workers: int):
        self.work, self.workers = work, workers
        self.state_path = work / "state.json"
        self.results_path = REPO / "benchmarks" / "results" / "transfer_study.json"
        if self.state_path.exists():
            self.state: dict[str, Any] = json.loads(self.state_path.read_text())
        elif self.results_path.exists():  # a fresh checkout: what earlier runs recorded, policies aside
            self.state = json.loads(self.results_path.read_text())["units"]
            self.mine = set(self.state)
        else:
            self.state = {}
        self.mine: set[str] = getattr(self, "mine", set())  # units this process ran (or adopted)

    def save(self) -> None:
        """Write this process's units over what is on disk (another run may have added its own)."""
        disk = json.loads(self.state_path.read_text()) if self.state_path.exists() else {}
        self.state = {**disk, **{k: v for k, v in self.state.items() if k in self.mine}}
        self.state_path.write_text(json.dumps(self.state, indent=1))
        self.results_path.write_text(json.dumps({"machine": machine(), "units": self.state}, indent=1))

    def demos(self, task: str, n: int = 100):  # noqa: ANN201 - DemoSet
        path = self.work / "demos" / f"{task}-{n}.hdf5"
        if not path.exists():
            from sdp.sim.scripted import collect_demos

            path.parent.mkdir(parents=True, exist_ok=True)
            demos, _ = collect_demos(task, n, seed=DEMO_SEED[task], noise=0.05, jitter=0.5)
            write_demos(path, demos)
        return read_demos(path)

    def folder(self, name: str) -> Path:
        return self.work / "policies" / name.replace("/", "__")

    def evaluate(self, folder: Path, task: str, episodes: int) -> dict[str, Any]:
        r = inlib.evaluate_saved(folder, task, episodes, EVAL_SEED, None, self.workers)
        return {
            k: r[k] for k in ("success_rate", "ci95", "n_episodes", "successes", "mean_steps", "wall_time")
        }

    def adopt(self, unit: Unit, bundles: list[Path]) -> None:
        """Record `unit` from a registry's exported bundles instead of training it (its policy is
        one snapshot of those tasks), evaluated like a trained unit."""
        folder = self.folder(unit.name)
        policy = snapshot.from_bundles(bundles)
        snapshot.save(policy, folder)
        final = self.evaluate(folder, unit.task, unit.episodes)
        rec = {"unit": dict(unit.__dict__), "adopted_from": [str(b) for b in bundles], "final": final}
        rec["curve"] = [{"step": unit.steps, **final}]
        rec["old"] = {t: self.evaluate(folder, t, unit.episodes) for t in unit.eval_old}
        rec["also"] = {}
        rec["mi"] = {k: task_expert_mi(policy, k) for k in ("frequency", "usage")}
        self.state[unit.name] = rec
        self.mine.add(unit.name)
        print(f"{unit.name}: adopted, {final['success_rate']:.2f} {final['ci95']} n={final['n_episodes']}")
        self.save()

    def run(self, unit: Unit, as_parent: bool = False) -> None:
        if unit.name in self.state and "final" in self.state[unit.name]:
            if not as_parent or self.folder(unit.name).exists():
                print(f"{unit.name}: recorded, skipping")
                return
            print(f"{unit.name}: recorded, but its policy is not here: training it again", flush=True)
        if unit.parent is not None:
            self.run(UNITS[unit.parent], as_parent=True)
            policy = snapshot.load(self.folder(unit.parent))
        else:
            policy = SparseDiffusionPolicy(ModelConfig(**unit.model))
        rec: dict[str, Any] = {"unit": {k: v for k, v in unit.__dict__.items()}, "curve": []}
        self.state[unit.name] = rec
        self.mine.add(unit.name)
        cfg = TrainConfig(steps=unit.steps, **unit.train)
        tmp = self.work / "checkpoint"

        def on_checkpoint(step: int, pol: SparseDiffusionPolicy) -> None:
            if unit.curve_every and step % unit.curve_every == 0 and step < unit.steps:
                snapshot.save(pol, tmp)
                r = self.evaluate(tmp, unit.task, unit.curve_episodes)
                rec["curve"].append({"step": step, **r})
                print(f"  {unit.name} step {step}: {r['success_rate']:.2f} {r['ci95']}", flush=True)
                self.save()

        def progress(p) -> None:  # noqa: ANN001
            if p.step % 250 == 0 or p.step == p.total_steps:
                print(
                    f"  {unit.name} {p.step}/{p.total_steps} loss {p.loss:.4f} {p.samples_per_s:.0f}/s",
                    flush=True,
                )

        t0 = time.perf_counter()
        res = run_stage(
            policy,
            unit.stage,
            {t: self.demos(t) for t in unit.task.split("+")},
            cfg,
            progress=progress,
            on_checkpoint=on_checkpoint,
            **unit.stage_opts,
        )
        rec["train"] = {
            "steps": res.train.steps,
            "wall_s": round(res.train.wall_s, 1),
            "samples_per_s": round(res.train.samples_per_s, 1),
            "final_loss": res.train.final_loss,
            "loss_history": res.train.history[:: max(1, len(res.train.history) // 40)],
            "val_history": res.train.val_history,
            "selected_step": res.train.selected_step,
            "lr": cfg.transfer_lr if unit.stage == "transfer" and cfg.transfer_lr is not None else cfg.lr,
            "params": policy.param_counts(unit.task.split("+")[0]),
        }
        snapshot.save(policy, self.folder(unit.name))
        first, *others = unit.task.split("+")
        final = self.evaluate(self.folder(unit.name), first, unit.episodes)
        rec["curve"].append({"step": unit.steps, **final})
        rec["final"] = final
        rec["old"] = {t: self.evaluate(self.folder(unit.name), t, unit.episodes) for t in unit.eval_old}
        rec["also"] = {t: self.evaluate(self.folder(unit.name), t, unit.episodes) for t in others}
        # task-expert mutual information per layer over every task now in the policy
        rec["mi"] = {k: task_expert_mi(policy, k) for k in ("frequency", "usage")}
        rec["wall_s"] = round(time.perf_counter() - t0, 1)
        print(f"{unit.name}: {final['success_rate']:.2f} {final['ci95']} n={final['n_episodes']}", flush=True)
        self.save()


def machine() -> dict[str, Any]:
    """The host, recorded with every result: CPU model, torch threads and versions."""
    info = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    cpu = next((ln.split(":", 1)[1].strip() for ln in info.splitlines() if ln.startswith("model name")), "")
    return {
        "cpu": cpu or platform.processor(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("units", nargs="*", help="units to run (their parents run first)")
    ap.add_argument(
        "--work", type=Path, default=REPO / "paper-work" / "transfer", help="demos, policies, state"
    )
    ap.add_argument("--workers", type=int, default=2, help="evaluation processes")
    ap.add_argument("--threads", type=int, default=2, help="torch threads for training")
    ap.add_argument("--list", action="store_true", help="list the units")
    ap.add_argument(
        "--adopt",
        action="append",
        default=[],
        metavar="UNIT=BUNDLE,BUNDLE",
        help="record UNIT from `sdp export` bundles of a registry (in task order) instead of training it",
    )
    ap.add_argument("--table", action="store_true", help="print the table of recorded units")
    a = ap.parse_args()
    if a.list:
        for u in UNITS.values():
            print(f"{u.name:24s} {u.stage:9s} from {u.parent or '-':14s} {u.steps:5d} steps  {u.why}")
        return
    a.work.mkdir(parents=True, exist_ok=True)
    study = Study(a.work, a.workers)
    torch.set_num_threads(a.threads)
    for spec in a.adopt:
        name, _, files = spec.partition("=")
        study.adopt(UNITS[name], [Path(f) for f in files.split(",")])
    for name in a.units:
        study.run(UNITS[name])
    if a.table or not a.units:
        print(table(study.state))


if __name__ == "__main__":
    main()
