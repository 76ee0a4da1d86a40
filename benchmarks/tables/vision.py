"""docs/results.md's camera section, from benchmarks/vision_lift.py's JSON (issue 15's result run)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from benchmarks.tables.render import cell
from sdp.config import ModelConfig

# the run's options that the command line shows when set
FLAGS = (
    "demos",
    "noise",
    "jitter",
    "object_seeds",
    "obs_steps",
    "random_crop",
    "width",
    "batch",
    "lr",
    "steps",
    "eval_every",
    "eval_episodes",
    "can_episodes",
    "shared_encoder",
    "only",
)
# left out of the command line at their default
DEFAULTS = {"demos": "100", "noise": "0.05", "jitter": "0.5", "object_seeds": "1", "obs_steps": "2"}
# what runs recorded before an option existed ran with
BEFORE = {"noise": "0.0", "jitter": "0.0", "random_crop": "True"}
SWITCHES = {"random_crop", "shared_encoder"}  # options without a value: given (True) or not


def command(args: dict[str, str]) -> str:
    """The vision_lift.py command line that reproduces a run recorded with `args`."""
    args = {**BEFORE, **args}
    flags = [
        f"--{k.replace('_', '-')}" + ("" if k in SWITCHES else f" {args[k]}")
        for k in FLAGS
        if args.get(k) not in (None, "None", DEFAULTS.get(k))
        and (k != "eval_episodes" or args.get("eval_every") not in (None, "None"))
    ]
    return " ".join(["python benchmarks/vision_lift.py", *flags])


RESULTS = Path(__file__).resolve().parents[1] / "results" / "vision_lift.json"  # what that command writes
# the same chain with one encoder for every task (vision_lift.py --shared-encoder --results ...)
SHARED = RESULTS.with_name("vision_lift_shared.json")


def _minutes(s: float | None) -> str:
    return "—" if s is None else f"{s / 60:.1f} min"


def _trainable(params: dict[str, Any], word: str = "") -> str | None:
    """'T of N[ word] (share)' from a stage's parameter counts, or None without them."""
    if not params.get("total"):
        return None
    t, n = params["trainable"], params["total"]
    return f"{t:,} of {n:,}{' ' + word if word else ''} ({t / n:.1%})"


def _stage(r: dict[str, Any], task: str) -> str:
    """'trainable of total (share) | success' of one stage of a run."""
    params = ((r.get(task) or {}).get("train") or {}).get("params") or {}
    return f"{_trainable(params) or '—'} | {cell((r.get(task) or {}).get('evaluate'))}"


def ownership_section(own: dict[str, Any], shared: dict[str, Any]) -> list[str]:
    """Issue 15's two ways of keeping older tasks' cameras unchanged, side by side: each task owns
    its encoders, or one encoder is trained at the base stage and frozen after it."""
    after = lambda r: cell((r.get("lift_after_can") or {}).get("evaluate"))  # noqa: E731
    rows = [
        "| Encoders | lift: trainable | lift | can: trainable | can | lift after can |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in (("own per task (default)", own), ("one shared, frozen after lift", shared)):
        rows.append(f"| {name} | {_stage(r, 'lift')} | {_stage(r, 'can')} | {after(r)} |")
    cmd = command(((shared.get("can") or {}).get("train") or {}).get("args") or shared.get("args", {}))
    return [
        "",
        "Who owns the camera encoders. With `--shared-encoder` (`ModelConfig.vision_shared`) one encoder",
        "serves both tasks' cameras: lift's base stage trains it and can's stage finds it frozen, so can",
        "trains its experts, router and linear map on lift's features, and no encoder of its own. Same",
        f"demos and steps; command `{cmd}`",
        "(after the same with `--only lift --demos 200 --object-seeds 20`).",
        "",
        *rows,
    ]


def vision_section(path: Path = RESULTS, shared: Path = SHARED) -> list[str]:
    """Markdown lines for the run recorded at `path` (what it holds so far), or none without one;
    with the shared-encoder run at `shared` beside it once both have their can stage."""
    if not path.exists():
        return []
    r: dict[str, Any] = json.loads(path.read_text())
    args = r.get("args", {})
    # each stage's own options (vision_lift.py keeps them per phase; older files: the run's)
    staged = {t: ((r.get(t) or {}).get("train") or {}).get("args") for t in ("lift", "can")}
    if len({json.dumps(a, sort_keys=True) for a in staged.values() if a}) > 1:
        # lift and can ran with other options: say each stage's
        lift_a, can_a = staged["lift"] or {}, staged["can"] or {}
        per_stage = (
            f"lift {lift_a.get('steps')} steps on {lift_a.get('demos')} scripted demos, can "
            f"{can_a.get('steps')} steps on {can_a.get('demos')},"
        )
        cmd = f"`{command(lift_a)}`, then `{command(can_a)}`"
        args = lift_a
    else:
        args = staged["lift"] or args
        per_stage = f"{args.get('steps')} steps per stage, {args.get('demos')} scripted demos per task,"
        cmd = f"`{command(args)}`"
    randomly = {**BEFORE, **args}.get("random_crop") == "True"
    crops = (
        "random 76×76 crops in training, the centre crop acting"
        if randomly
        else "the centre 76×76 window in training and acting"
    )
    out = [
        "## Camera observations: lift, then can, from images (issue 15)",
        "",
        "Through the service (`sdp serve`, learn and evaluate jobs). The tasks observe `agentview_image` and",
        f"`robot0_eye_in_hand_image` (84×84, {crops}) and",
        "the proprioception `robot0_eef_pos`, `robot0_eef_quat`, `robot0_gripper_qpos`: no object state.",
        f"Each camera goes through the task's own small CNN (GroupNorm, spatial softmax at temperature "
        f"{r.get('vision_temperature', 1.0)}; first conv {args.get('width') if args.get('width') not in (None, 'None') else ModelConfig().vision_width}",
        f"channels), batch {args.get('batch')}, peak lr {args.get('lr') if args.get('lr') not in (None, 'None') else '1e-3'}, "  # runs before --lr trained at 1e-3
        + per_stage,
        f"rendered live with both cameras. Evaluations place episode i at episode_seed({args.get('eval_seed', 0)}, i).",
        f"Command: {cmd} (resumable by phase; data in `paper-work/vision_lift`)."
        + (f" Host: {r['cpu']}." if r.get("cpu") else ""),
        "",
        "| Phase | Wall | Detail |",
        "|---|---|---|",
    ]
    for task in ("lift", "can"):
        rend = (r.get("render") or {}).get(task)
        if rend and "wall_s" in rend:
            out.append(
                f"| render {task} demos | {_minutes(rend['wall_s'])} | {rend['demos']} demos, {rend['samples']:,} frames × 2 cameras |"
            )
        tr = (r.get(task) or {}).get("train")
        if tr:
            detail = (
                f"{tr.get('steps')} steps at {tr.get('samples_per_s')} samples/s, {tr.get('stage')} stage"
            )
            trainable = _trainable(tr.get("params") or {}, "trainable")
            if trainable:
                detail += f", {trainable}"
            out.append(f"| train {task} | {_minutes(tr.get('train_wall_s'))} | {detail} |")
        ev = (r.get(task) or {}).get("evaluate")
        if ev:
            share = ev.get("render_share")
            out.append(
                f"| evaluate {task} | {_minutes(ev.get('wall_s'))} | {ev['n_episodes']} episodes, mean "
                f"{ev.get('mean_steps')} env steps, {100 * (share or 0):.0f}% of rollout time rendering |"
            )
    after = (r.get("lift_after_can") or {}).get("evaluate")
    out += ["", "| Task | Success |", "|---|---|"]
    early = (r.get("lift") or {}).get("evaluate_on_demo_placements")
    if early:
        out.append(f"| lift, on the demos' own placements (seed 0) | {cell(early)} |")
    for task in ("lift", "can"):
        ev = (r.get(task) or {}).get("evaluate")
        out.append(f"| {task}, after its own stage | {cell(ev)} |")
    if after:
        same = r.get("lift_episodes_identical_after_can")
        out.append(
            f"| lift, after can's stage | {cell(after)} ({'identical' if same else 'NOT identical'} episode by episode) |"
        )
    for task in ("lift", "can"):
        curve = ((r.get(task) or {}).get("train") or {}).get("curve")
        if curve:
            pts = ", ".join(f"{p['success_rate']:.2f} at {p['step']}" for p in curve)
            out.append(
                f"\n{task}'s success while it trained ({curve[0]['episodes']} episodes a point): {pts}."
            )
    if shared.exists() and r.get("can"):
        other = json.loads(shared.read_text())
        if other.get("can"):
            out += ownership_section(r, other)
    notes = [f"- {n}" for n in r.get("notes", [])]
    out += ["", *notes] if notes else []
    return [*out, ""]
