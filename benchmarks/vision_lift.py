"""Issue 15's result run, through the service: lift from two cameras plus proprioception, then can
from cameras as a continual stage, with lift bit-identical after it.

    .venv/bin/python benchmarks/vision_lift.py [--demos 100] [--steps 3000] [--episodes 50] [--size 84]
        [--encoder cnn|resnet18] [--width 16] [--batch 256] [--only render] [--data-dir DIR]

Phases, each timed: render (scripted demos recorded with both cameras, sdp.sim.scripted with
sdp.sim.cameras, the default render speed-ups), train (a learn job on `sdp serve`: the task observes
agentview_image, robot0_eye_in_hand_image, robot0_eef_pos, robot0_eef_quat, robot0_gripper_qpos;
no object state), evaluate (an evaluate job: robosuite rollouts rendering the task's cameras).
Then can the same way as a continual stage, and lift evaluated again on the same seeds.

Writes <data-dir>/vision_lift.json (default paper-work/vision_lift), and after every phase a copy in
benchmarks/results/vision_lift.json: wall times, training samples/s, success rates with Wilson 95%
intervals, each evaluation's rendering share, and the continual stage's golden check. The data dir
keeps the demos and the registry: a second run reuses the demo files.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.tables.service_run import Service, wait_job  # noqa: E402
from sdp.config import VISION_TEMPERATURE, ModelConfig, TrainConfig  # noqa: E402
from sdp.data.robomimic import write_demos  # noqa: E402
from sdp.machine import cpu_model  # noqa: E402
from sdp.sim.cameras import DEFAULT_CAMERAS, Cameras  # noqa: E402
from sdp.sim.scripted import collect_demos  # noqa: E402

KEYS = [
    "robot0_eef_pos",
    "robot0_eef_quat",
    "robot0_gripper_qpos",
    "agentview_image",
    "robot0_eye_in_hand_image",
]


def render(
    task: str,
    n: int,
    size: int,
    out: Path,
    seed: int,
    object_seeds: int,
    noise: float,
    jitter: float,
) -> dict[str, Any]:
    """Scripted demos of `task` with both cameras, written to `out` with its timings beside it in
    `<out>.json` (both reused when they exist: `--render TASK` may have made them in another process).

    `object_seeds` > 1 spreads the demos over that many envs (sdp.sim.scripted.collect_demos), so
    that the cube's size varies across them as it does between an evaluation's env and theirs."""
    meta = out.with_suffix(".json")
    if out.exists():
        return {**(json.loads(meta.read_text()) if meta.exists() else {}), "file": str(out), "reused": True}
    t0 = time.perf_counter()
    cams = Cameras(DEFAULT_CAMERAS, size, size)
    demos, _ = collect_demos(
        task, n, seed=seed, noise=noise, jitter=jitter, cameras=cams, object_seeds=object_seeds
    )
    tmp = out.with_suffix(".partial.hdf5")
    write_demos(tmp, demos)
    wall = time.perf_counter() - t0
    rec = {
        "file": str(out),
        "demos": len(demos.episodes),
        "samples": demos.n_samples,
        "wall_s": wall,
        "object_seeds": object_seeds,
    }
    meta.write_text(json.dumps(rec))
    tmp.rename(out)  # whole or absent: a run that reads it never sees half a file
    return rec


def learn(client: Any, task: str, dataset: Path, steps: int, opts: dict[str, Any]) -> dict[str, Any]:
    """`opts`: more of the learn call's options (the curve's eval_every / eval_episodes / eval_seed,
    random_crop)."""
    t0 = time.perf_counter()
    job = wait_job(client, client.learn(task, dataset, steps=steps, obs_keys=KEYS, **opts), f"learn {task}")
    res = job.get("result") or {}
    keep = (
        "stage",
        "version",
        "steps",
        "final_loss",
        "val_loss",
        "train_wall_s",
        "samples_per_s",
        "params",
        "golden_check",
        "curve",
    )
    return {"wall_s": time.perf_counter() - t0, **{k: res[k] for k in keep if k in res}}


def evaluated(client: Any, task: str, episodes: int, seed: int, max_steps: int | None) -> dict[str, Any]:
    t0 = time.perf_counter()
    job = wait_job(
        client, client.evaluate(task, episodes=episodes, seed=seed, max_steps=max_steps), f"eval {task}"
    )
    r = job["result"]
    eps = r.get("episodes") or []
    wall, rend = sum(e.get("wall_time", 0.0) for e in eps), sum(e.get("render_time", 0.0) for e in eps)
    out = {k: r[k] for k in ("success_rate", "ci95", "n_episodes", "successes", "mean_steps") if k in r}
    out.update(
        version=r.get("version"),
        wall_s=time.perf_counter() - t0,
        render_share=rend / wall if wall else None,
        episode_success=[bool(e["success"]) for e in eps],
    )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demos", type=int, default=100, help="scripted demos per task")
    ap.add_argument("--steps", type=int, default=3000, help="optimizer steps per stage")
    ap.add_argument("--episodes", type=int, default=50, help="evaluation episodes per task")
    ap.add_argument(
        "--can-episodes",
        type=int,
        default=None,
        help="episodes of can's own evaluation (default: --episodes). Can's episodes run up to 400 "
        "steps, each rendering both cameras; lift after can always runs --episodes, to compare "
        "episode by episode",
    )
    ap.add_argument("--size", type=int, default=84, help="camera frames are size x size")
    ap.add_argument("--encoder", default="cnn", choices=["cnn", "resnet18"])
    ap.add_argument(
        "--obs-steps",
        type=int,
        default=ModelConfig().n_obs_steps,
        help="frames of observation history the policy sees (ModelConfig.n_obs_steps)",
    )
    ap.add_argument(
        "--width",
        type=int,
        default=ModelConfig().vision_width,
        help="channels of the cnn's first conv (default: ModelConfig's)",
    )
    ap.add_argument(
        "--shared-encoder",
        action="store_true",
        default=None,
        help="one camera encoder for every task and camera (ModelConfig.vision_shared): lift's base stage "
        "trains it, can's stage finds it frozen. Default: each task owns one encoder per camera",
    )
    ap.add_argument(
        "--random-crop",
        action="store_true",
        default=None,
        help="train on random 76x76 crops (the learn call's random_crop; runs before session 17 all did). "
        "Default: the server's, the centre window",
    )
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument(
        "--lr", type=float, default=TrainConfig().lr, help="peak learning rate (default: TrainConfig's)"
    )
    ap.add_argument("--max-steps", type=int, default=None, help="episode step cap (default: the task's)")
    ap.add_argument(
        "--eval-every",
        type=int,
        default=None,
        help="record each stage's success curve every this many steps (the learn call's eval_every)",
    )
    ap.add_argument(
        "--eval-episodes", type=int, default=10, help="episodes per curve point (with --eval-every)"
    )
    ap.add_argument("--seed", type=int, default=0, help="the demos' seed")
    ap.add_argument(
        "--noise",
        type=float,
        default=0.05,
        help="the demonstrator's action noise (the clean action is recorded: recovery data, as in DART); "
        "`sdp demos generate`'s default, which the state policies' demos have. Runs before this option "
        "had none",
    )
    ap.add_argument(
        "--jitter",
        type=float,
        default=0.5,
        help="the demonstrator's waypoint jitter (`sdp demos generate`'s default)",
    )
    ap.add_argument(
        "--object-seeds",
        type=int,
        default=1,
        help="spread the demos over this many envs (seeds --seed onwards), so that objects whose size "
        "robosuite draws when it builds an env (Lift's cube) vary across the demos",
    )
    ap.add_argument(
        "--eval-seed",
        type=int,
        default=100_000,
        help="evaluations' seed: episode_seed(eval_seed, i) places episode i, disjoint from the demos' placements",
    )
    ap.add_argument(
        "--only",
        choices=["render", "lift"],
        help="stop after this phase (render, or lift's train and evaluate)",
    )
    ap.add_argument(
        "--render",
        choices=["lift", "can"],
        help="only render this task's demos (its file and timings, not the report): run it beside the "
        "main run to have can's frames ready when lift is done",
    )
    ap.add_argument("--data-dir", type=Path, default=ROOT / "paper-work" / "vision_lift")
    ap.add_argument(
        "--results",
        type=Path,
        default=ROOT / "benchmarks" / "results" / "vision_lift.json",
        help="where the copy of the run's record goes (docs/results.md's camera section reads the default)",
    )
    args = ap.parse_args()
    d = args.data_dir
    d.mkdir(parents=True, exist_ok=True)

    def frames_file(task: str) -> Path:  # the task's demos with both cameras, rendered once
        return d / f"{task}_im{args.size}.hdf5"

    def render_task(t: str) -> dict[str, Any]:
        opts = (args.seed, args.object_seeds, args.noise, args.jitter)
        return render(t, args.demos, args.size, frames_file(t), *opts)

    if args.render:
        print(json.dumps(render_task(args.render)))
        return
    out = d / "vision_lift.json"
    # Resumable: every finished phase is saved at once, and a rerun skips the phases already in the file
    # (the registry lives in <data-dir>/service, so the tasks learnt so far are still there).
    report: dict[str, Any] = json.loads(out.read_text()) if out.exists() else {}
    # Each phase keeps the options it ran with: a resumed run may give can other options (fewer demos,
    # steps or episodes) than lift had. Phases recorded before phases kept them ran with the file's args.
    mine = {k: str(v) for k, v in vars(args).items()}
    for section in (report.get(name) for name in ("render", "lift", "can", "lift_after_can")):
        for rec in (section or {}).values():
            if isinstance(rec, dict) and "args" not in rec and "args" in report:
                rec["args"] = report["args"]
    # the spatial softmax temperature the service gives new camera tasks (TaskSpec.vision_temperature)
    report.update(
        args=mine,
        keys=KEYS,
        vision_temperature=VISION_TEMPERATURE,
        cpu=f"{cpu_model()} ({os.cpu_count()} cores)",
    )

    def save() -> None:  # the run's record and its copy in benchmarks/results, after every phase
        for f in (out, args.results):
            f.write_text(json.dumps(report, indent=2))

    def phase(path: tuple[str, str], fn: Any) -> None:
        section = report.setdefault(path[0], {})
        if path[1] in section:
            print(f"{path[0]} {path[1]}: done before, kept")
            return
        section[path[1]] = {**fn(), "args": mine}
        save()

    def rendered(t: str) -> None:
        phase(("render", t), lambda: render_task(t))

    if args.only == "render":
        rendered("lift")
        rendered("can")
        return
    model = {"vision_encoder": args.encoder, "vision_width": args.width, "n_obs_steps": args.obs_steps}
    if args.shared_encoder:
        model["vision_shared"] = True
    env = {
        "SDP_MODEL_CONFIG": json.dumps(model),
        "SDP_TRAIN_CONFIG": json.dumps({"batch_size": args.batch, "lr": args.lr}),
    }
    opts: dict[str, Any] = (  # the learn call's options beyond steps and keys
        {"eval_every": args.eval_every, "eval_episodes": args.eval_episodes, "eval_seed": args.eval_seed}
        if args.eval_every
        else {}
    )
    if args.random_crop:
        opts["random_crop"] = True
    ev = lambda t, n=args.episodes: lambda: evaluated(client, t, n, args.eval_seed, args.max_steps)  # noqa: E731
    with Service(d / "service", env) as client:
        rendered("lift")
        phase(("lift", "train"), lambda: learn(client, "lift", frames_file("lift"), args.steps, opts))
        phase(("lift", "evaluate"), ev("lift"))
        if args.only == "lift":
            return
        rendered("can")
        phase(("can", "train"), lambda: learn(client, "can", frames_file("can"), args.steps, opts))
        phase(("can", "evaluate"), ev("can", args.can_episodes or args.episodes))
        phase(("lift_after_can", "evaluate"), ev("lift"))
    same = (
        report["lift_after_can"]["evaluate"]["episode_success"]
        == report["lift"]["evaluate"]["episode_success"]
    )
    report["lift_episodes_identical_after_can"] = same
    save()
    for t in ("lift", "can"):
        e, tr = report[t]["evaluate"], report[t]["train"]
        print(
            f"{t}: success {e['success_rate']:.2f} [{e['ci95'][0]:.2f}, {e['ci95'][1]:.2f}] over {e['n_episodes']} "
            f"episodes; train {tr.get('train_wall_s')} s at {tr.get('samples_per_s')} samples/s; evaluate "
            f"{e['wall_s']:.0f} s ({100 * (e['render_share'] or 0):.0f}% rendering)"
        )
    after = report["lift_after_can"]["evaluate"]
    print(f"lift after can: {after['success_rate']:.2f}, episode by episode the same: {same}")


if __name__ == "__main__":
    main()
