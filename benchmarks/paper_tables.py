"""The paper's tables at CPU scale: continual (A), transfer (B), multitask (C) and the MI ablation.

SDP stages run as real jobs through the service (`sdp serve`: API + embedded Celery worker, one
registry per lineage); their evaluations are the service's evaluate jobs. Baselines the registry
cannot hold run in-library on the same code path (sdp.pipeline.run_stage + sdp.sim.evaluate): FFT
(fine-tuning rewrites old experts), TCD (dense, no experts) and, since the HTTP learn call takes one
dataset, the multitask SDP row. Every unit of work is recorded in a state file as soon as it ends,
so a rerun resumes and a table can be built over several runs.

    python benchmarks/paper_tables.py              # full: 150 demos/task, 50 episodes/cell
    python benchmarks/paper_tables.py --quick --out /tmp/tables   # smoke test, a few minutes
    python benchmarks/paper_tables.py --only A,B   # some tables only
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere

import os  # noqa: E402

# In-library stages train in this process beside the service's worker: spinning OpenMP threads of two
# processes on the same cores ran 5-7x slower (see workers/app.py). Set before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import json
import multiprocessing
import platform
import shlex
import sqlite3
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import torch

from benchmarks.tables import inlib, render, service_run, snapshot
from benchmarks.tables.state import State
from sdp.bundle import load_bundle
from sdp.data.robomimic import read_demos, write_demos
from sdp.data.types import DEFAULT_OBS_KEYS
from sdp.seeding import episode_seed

TASKS = ("lift", "can", "square", "stack")
DEMO_SEED = {"lift": 0, "can": 1, "square": 2, "stack": 3}  # demos: episode_seed(DEMO_SEED[t], i)
QUICK_MODEL = {
    "n_layer": 2,
    "n_emb": 64,
    "n_head": 4,
    "expert_hidden": 64,
    "n_experts": 4,
    "n_new_experts": 2,
}
EVAL_SEED = 100_000  # evaluations: episode_seed(EVAL_SEED, i) -- checked disjoint from the demos'


def parse() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--quick",
        action="store_true",
        help="smoke test: tiny model, 4 demos, 20 steps, 5 episodes of <=40 steps per cell",
    )
    ap.add_argument("--out", type=Path, default=None, help="write everything here instead of into the repo")
    ap.add_argument("--only", default="A,B,C,ablation", help="comma-separated tables: A, B, C, ablation")
    ap.add_argument("--demos", type=int, default=150, help="scripted demos attempted per task")
    ap.add_argument("--episodes", type=int, default=50, help="evaluation episodes per cell")
    ap.add_argument("--steps", type=int, default=3000, help="training steps per stage")
    ap.add_argument(
        "--square-steps", type=int, default=None, help="steps for square's stages (default --steps)"
    )
    ap.add_argument("--multitask-steps", type=int, default=None, help="Table C steps (default 2 x --steps)")
    ap.add_argument("--eval-workers", type=int, default=2, help="processes per in-library evaluation")
    ap.add_argument("--max-steps", type=int, default=None, help="episode step cap (default: each task's own)")
    ap.add_argument(
        "--curve-points",
        type=int,
        default=4,
        help="Table A: evaluate each stage's task this many times while it trains, plus step 0 (for FWT and AUC)",
    )
    ap.add_argument("--curve-episodes", type=int, default=10, help="episodes per point of those curves")
    ap.add_argument(
        "--render",
        action="store_true",
        help="only rewrite docs/results.md and the JSON from the recorded state (give the run's other options too)",
    )
    return ap.parse_args()


def make_demos(task: str, attempts: int, path: Path) -> dict[str, Any]:
    """Scripted demos for `task` (fixed seeds, action noise and waypoint jitter), written to `path`."""
    from sdp.sim.scripted import collect_demos

    path.parent.mkdir(parents=True, exist_ok=True)
    demos, stats = collect_demos(task, attempts, seed=DEMO_SEED[task], noise=0.05, jitter=0.5)
    write_demos(path, demos)
    return {"kept": stats.kept, "attempted": stats.attempted, "mean_length": stats.mean_length}


class Harness:
    def __init__(self, a: argparse.Namespace):
        self.a = a
        if a.quick:
            a.demos, a.episodes, a.steps, a.eval_workers = 4, 5, 20, 1
            a.max_steps = a.max_steps or 40
            a.curve_points, a.curve_episodes = 2, 1
        # quick: a tiny model, so that the smoke test checks the path, not the learning
        self.model = QUICK_MODEL if a.quick else {}
        self.svc_env = {"SDP_MODEL_CONFIG": json.dumps(self.model), "SDP_EVAL_WORKERS": str(a.eval_workers)}
        self.steps = {t: a.steps for t in TASKS}
        self.steps["square"] = a.square_steps or a.steps
        self.mt_steps = a.multitask_steps or 2 * a.steps
        repo = Path(__file__).resolve().parents[1]
        if a.out:
            self.work = self.results = self.docs = a.out
        else:
            self.work, self.results, self.docs = (
                repo / "paper-work",
                repo / "benchmarks/results",
                repo / "docs",
            )
        for p in (self.work, self.results, self.docs):
            p.mkdir(parents=True, exist_ok=True)
        name = "paper_tables_quick" if a.quick else "paper_tables"
        self.state = State(self.results / f"{name}_state.json")
        self.md = self.docs / ("results_quick.md" if a.quick else "results.md")
        self.only = set(a.only.split(","))
        self.t0 = time.perf_counter()

    # -- data --------------------------------------------------------------------------------------
    def demos(self, task: str) -> Path:
        path = self.work / "data" / f"{task}.hdf5"
        if not path.exists():
            self.state.data["units"].pop(f"demos/{task}", None)
        self.state.once(f"demos/{task}", lambda: make_demos(task, self.a.demos, path))
        return path

    def all_demos(self) -> None:
        """Every task's demo set; the missing ones are generated in parallel (one process per core)."""
        missing = [t for t in TASKS if not (self.work / "data" / f"{t}.hdf5").exists()]
        workers = min(len(missing), os.cpu_count() or 1, self.a.eval_workers)
        if workers > 1:
            with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
                t0 = {t: time.perf_counter() for t in missing}
                futures = {
                    t: pool.submit(make_demos, t, self.a.demos, self.work / "data" / f"{t}.hdf5")
                    for t in missing
                }
                for t, fut in futures.items():
                    out = fut.result()
                    self.state.put(f"demos/{t}", {**out, "wall_s": round(time.perf_counter() - t0[t], 1)})
        for t in TASKS:
            self.demos(t)

    def check_seeds_disjoint(self) -> None:
        demo = {episode_seed(DEMO_SEED[t], i) for t in TASKS for i in range(self.a.demos)}
        ev = {episode_seed(EVAL_SEED, i) for i in range(self.a.episodes)}
        if demo & ev:
            raise SystemExit("evaluation seeds overlap the demonstration seeds")

    # -- service lineages --------------------------------------------------------------------------
    def curve(self, task: str) -> dict[str, Any] | None:
        """Table A's success curve during a stage: step 0 and `--curve-points` more, on EVAL_SEED."""
        if self.a.curve_points <= 0:
            return None
        every = max(1, self.steps[task] // self.a.curve_points)
        return {
            "every": every,
            "episodes": self.a.curve_episodes,
            "max_steps": self.a.max_steps,
            "seed": EVAL_SEED,
        }

    def service_chain(
        self, lineage: str, prefix: str, chain: list[tuple[str, str]], evals: str, env=None
    ) -> None:
        """Stages (task, mode) on one registry; after stage i evaluate all tasks so far or only the new one."""
        svc_dir = self.work / "services" / lineage
        with service_run.Service(svc_dir, {**self.svc_env, **(env or {})}) as client:
            for i, (task, mode) in enumerate(chain, 1):
                data = self.demos(task)
                self.state.once(
                    f"{prefix}/s{i}/train",
                    lambda task=task, data=data, mode=mode: (
                        service_run.learn(
                            client,
                            task,
                            data,
                            mode,
                            self.steps[task],
                            self.curve(task) if prefix == "A/sdp" else None,
                        )
                        | {"task": task}
                    ),
                )
                targets = [t for t, _ in chain[:i]] if evals == "all" else [task]
                for t in targets:
                    self.state.once(
                        f"{prefix}/s{i}/eval/{t}",
                        lambda t=t: service_run.evaluate(
                            client, t, self.a.episodes, EVAL_SEED, self.a.max_steps
                        ),
                    )
                if lineage == "sdp" and i == 1:
                    self.export(client, "lift", self.work / "bundles" / "sdp-s1-lift.zip")
                if lineage == "sdp" and i == 2:
                    self.copy_registry(svc_dir, self.work / "services" / "transfer")

    def export(self, client, task: str, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        if not path.exists():
            client.export(task, path)

    def copy_registry(self, src: Path, dst: Path) -> None:
        """Online copy of a lineage's SQLite registry (the transfer lineage starts from A's stage 2)."""
        if (dst / "registry.db").exists():
            return
        dst.mkdir(parents=True, exist_ok=True)
        with sqlite3.connect(src / "registry.db") as s, sqlite3.connect(dst / "registry.db") as d:
            s.backup(d)

    # -- in-library --------------------------------------------------------------------------------
    def fft_chain(self) -> None:
        base = self.work / "bundles" / "sdp-s1-lift.zip"
        if not base.exists():
            raise SystemExit("Table A's FFT row starts from SDP's stage-1 lift policy: run the SDP row first")
        prev = None
        for i, task in enumerate(["lift", "can", "square"], 1):
            folder = self.work / "models" / f"fft-s{i}"
            if i == 1:
                self.state.once(
                    "A/fft/s1/train",
                    lambda: {
                        "from": "A/sdp/s1 (same lift policy)",
                        **(self.state.get("A/sdp/s1/train") or {}),
                    },
                )
                if not (folder / "policy.json").exists():
                    snapshot.save(load_bundle(base).policy, folder)
            else:

                def train(task=task, folder=folder, prev=prev) -> dict[str, Any]:
                    policy = snapshot.load(prev)
                    demos = {task: read_demos(self.demos(task), obs_keys=list(DEFAULT_OBS_KEYS))}
                    out = inlib.train_stage(
                        policy, "fft", demos, self.steps[task], self.curve(task), self.a.eval_workers
                    )
                    snapshot.save(policy, folder)
                    return out

                self.state.once(f"A/fft/s{i}/train", train)
            for t in ["lift", "can", "square"][:i]:
                key = f"A/fft/s{i}/eval/{t}"
                if i == 1:
                    self.state.once(
                        key, lambda: dict(self.state.get("A/sdp/s1/eval/lift") or {}, **{"from": "A/sdp/s1"})
                    )
                else:
                    self.state.once(key, lambda t=t, folder=folder: self.eval_inlib(folder, t))
            prev = folder

    def multitask(self, row: str) -> None:
        folder = self.work / "models" / f"multitask-{row}"

        def train() -> dict[str, Any]:
            from sdp.baselines import TCDPolicy
            from sdp.config import ModelConfig
            from sdp.policy import SparseDiffusionPolicy

            cls = TCDPolicy if row == "tcd" else SparseDiffusionPolicy
            policy = cls(ModelConfig(**self.model))
            demos = {t: read_demos(self.demos(t), obs_keys=list(DEFAULT_OBS_KEYS)) for t in TASKS}
            out = inlib.train_stage(policy, "base", demos, self.mt_steps)
            snapshot.save(policy, folder)
            return out

        self.state.once(f"C/{row}/train", train)
        for t in TASKS:
            self.state.once(f"C/{row}/eval/{t}", lambda t=t: self.eval_inlib(folder, t))

    def eval_inlib(self, folder: Path, task: str) -> dict[str, Any]:
        return inlib.evaluate_saved(
            folder, task, self.a.episodes, EVAL_SEED, self.a.max_steps, self.a.eval_workers
        )

    # -- run ---------------------------------------------------------------------------------------
    def run(self) -> None:
        self.check_seeds_disjoint()
        self.all_demos()
        self.render()
        if "A" in self.only or "B" in self.only:
            self.service_chain(
                "sdp", "A/sdp", [("lift", "auto"), ("can", "continual"), ("square", "continual")], "all"
            )
            self.render()
        if "A" in self.only:
            self.fft_chain()
            self.render()
        if "B" in self.only:
            with service_run.Service(self.work / "services" / "transfer", self.svc_env) as client:
                data = self.demos("stack")
                self.state.once(
                    "B/transfer/train",
                    lambda: (
                        service_run.learn(client, "stack", data, "transfer", self.steps["stack"])
                        | {"task": "stack"}
                    ),
                )
                self.state.once(
                    "B/transfer/eval/stack",
                    lambda: service_run.evaluate(
                        client, "stack", self.a.episodes, EVAL_SEED, self.a.max_steps
                    ),
                )
            with service_run.Service(self.work / "services" / "scratch", self.svc_env) as client:
                self.state.once(
                    "B/scratch/train",
                    lambda: (
                        service_run.learn(client, "stack", data, "auto", self.steps["stack"])
                        | {"task": "stack"}
                    ),
                )
                self.state.once(
                    "B/scratch/eval/stack",
                    lambda: service_run.evaluate(
                        client, "stack", self.a.episodes, EVAL_SEED, self.a.max_steps
                    ),
                )
            self.render()
        if "ablation" in self.only:
            env = {"SDP_MODEL_CONFIG": json.dumps({**self.model, "mi_weight": 0.0})}
            chain = [("lift", "auto"), ("can", "continual"), ("square", "continual")]
            self.service_chain("nomi", "ablation/nomi", chain, "new", env=env)
            self.render()
        if "C" in self.only:
            self.multitask("sdp")
            self.render()
            self.multitask("tcd")
            self.render()
        print(f"wrote {self.md}")

    def render(self) -> None:
        cpu = platform.processor() or platform.machine()
        units = self.state.data["units"]
        wall = sum(u.get("wall_s", 0) for u in units.values())
        summary_path = self.results / ("paper_tables_quick.json" if self.a.quick else "paper_tables.json")
        machine = f"{cpu}, {torch.get_num_threads()} torch threads, {platform.system()} {platform.release()}"
        if self.a.render and summary_path.exists():  # nothing ran here: keep the machine the units ran on
            machine = json.loads(summary_path.read_text()).get("meta", {}).get("machine", machine)
        meta = {
            "command": "python " + " ".join(shlex.quote(x) for x in sys.argv if x != "--render"),
            "machine": machine,
            "versions": f"python {platform.python_version()}, torch {torch.__version__}, robosuite 1.5.2, mujoco 3.3.7",
            "settings": f"{self.a.demos} demos attempted per task, {self.a.episodes} episodes per cell, "
            f"{self.steps} steps per stage, multitask {self.mt_steps} steps, eval seed {EVAL_SEED}",
            "wall": f"{wall / 60:.1f} min of recorded units ({len(units)} units)",
        }
        self.md.write_text(render.render(self.state, meta))
        summary_path.write_text(json.dumps({"meta": meta, "units": units}, indent=1))


if __name__ == "__main__":
    harness = Harness(parse())
    if harness.a.render:
        harness.render()
    else:
        harness.run()
