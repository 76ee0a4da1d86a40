"""docs/results.md's camera section (benchmarks/tables/vision.py), from a vision_lift.py JSON."""

from __future__ import annotations

import json
from pathlib import Path

from benchmarks.tables.vision import command, vision_section


def _eval(k: int) -> dict:
    return {"success_rate": k / 50, "ci95": [0.5, 0.9], "n_episodes": 50, "successes": k, "mean_steps": 110.0}


def test_the_section_gives_the_command_the_phases_and_the_curve(tmp_path: Path) -> None:
    args = {"width": "32", "batch": "128", "lr": "0.003", "steps": "3000", "demos": "100"}
    args |= {"eval_every": "1000", "eval_episodes": "10", "eval_seed": "100000"}
    curve = [
        {"step": s, "success_rate": r, "episodes": 10} for s, r in ((1000, 0.3), (2000, 0.6), (3000, 0.8))
    ]
    run = {
        "args": args,
        "vision_temperature": 0.1,
        "cpu": "AMD EPYC (2 cores)",
        "render": {"lift": {"wall_s": 300.0, "demos": 100, "samples": 4488}},
        "lift": {
            "train": {
                "steps": 3000,
                "samples_per_s": 150.0,
                "stage": "base",
                "train_wall_s": 2600.0,
                "curve": curve,
            },
            "evaluate": {**_eval(41), "wall_s": 240.0, "render_share": 0.7},
        },
        "notes": ["a note"],
    }
    path = tmp_path / "vision_lift.json"
    path.write_text(json.dumps(run))
    text = "\n".join(vision_section(path))

    # recorded before --random-crop: it trained on random crops
    cmd = "python benchmarks/vision_lift.py --noise 0.0 --jitter 0.0 --random-crop --width 32 --batch 128 --lr 0.003 --steps 3000 --eval-every 1000 --eval-episodes 10"
    assert (
        f"`{cmd}` (resumable by phase; data in `paper-work/vision_lift`). Host: AMD EPYC (2 cores)." in text
    )
    assert "temperature 0.1; first conv 32" in text
    assert "(84×84, random 76×76 crops in training, the centre crop acting)" in text
    assert "| train lift | 43.3 min | 3000 steps at 150.0 samples/s, base stage |" in text
    assert (
        "lift's success while it trained (10 episodes a point): 0.30 at 1000, 0.60 at 2000, 0.80 at 3000."
        in text
    )
    assert "| lift, after its own stage | 0.82 [0.50, 0.90] n=50 |" in text
    assert "| can, after its own stage | — |" in text
    assert text.rstrip().endswith("- a note")


def test_the_command_leaves_out_unset_options_and_a_curve_size_without_a_curve() -> None:
    args = {
        "width": "None",
        "batch": "128",
        "lr": "None",
        "steps": "3000",
        "eval_every": "None",
        "eval_episodes": "10",
    }
    # recorded before --noise and --jitter: the demos had neither
    assert (
        command(args)
        == "python benchmarks/vision_lift.py --noise 0.0 --jitter 0.0 --random-crop --batch 128 --steps 3000"
    )
    assert (
        command(args | {"noise": "0.05", "jitter": "0.5", "random_crop": "None"})
        == "python benchmarks/vision_lift.py --batch 128 --steps 3000"
    )
    assert command(args | {"obs_steps": "1", "random_crop": "True"}).endswith(
        "--jitter 0.0 --obs-steps 1 --random-crop --batch 128 --steps 3000"
    )


def test_no_run_no_section(tmp_path: Path) -> None:
    assert vision_section(tmp_path / "absent.json") == []


def test_stages_run_with_other_options_each_get_their_own_command(tmp_path: Path) -> None:
    """A resumed run may give can fewer demos and steps than lift: each stage's own options are
    kept with its phases (vision_lift.py) and the section says both."""
    common = {
        "width": "16",
        "batch": "128",
        "lr": "0.003",
        "eval_seed": "100000",
        "noise": "0.05",
        "jitter": "0.5",
    }
    lift_args = common | {"demos": "200", "object_seeds": "20", "steps": "6000", "only": "lift"}
    can_args = common | {"demos": "100", "steps": "3000", "can_episodes": "20"}
    train = {"steps": 6000, "samples_per_s": 400.0, "stage": "base", "train_wall_s": 1900.0}
    run = {
        "args": can_args,
        "render": {"lift": {"wall_s": 900.0, "demos": 200, "samples": 8993, "args": lift_args}},
        "lift": {"train": train | {"args": lift_args}, "evaluate": _eval(44) | {"args": lift_args}},
        "can": {
            "train": train | {"steps": 3000, "stage": "continual", "args": can_args},
            "evaluate": _eval(10) | {"n_episodes": 20, "args": can_args},
        },
    }
    path = tmp_path / "vision_lift.json"
    path.write_text(json.dumps(run))
    text = "\n".join(vision_section(path))
    assert "lift 6000 steps on 200 scripted demos, can 3000 steps on 100,\nrendered live" in text
    lift_cmd = "python benchmarks/vision_lift.py --demos 200 --object-seeds 20 --random-crop --width 16 --batch 128 --lr 0.003 --steps 6000 --only lift"
    can_cmd = "python benchmarks/vision_lift.py --random-crop --width 16 --batch 128 --lr 0.003 --steps 3000 --can-episodes 20"
    assert f"Command: `{lift_cmd}`, then `{can_cmd}` (resumable by phase" in text
    assert "| train can | 31.7 min | 3000 steps at 400.0 samples/s, continual stage |" in text


def test_a_shared_encoder_run_beside_the_main_one_gets_the_ownership_table(tmp_path: Path) -> None:
    def chain(trainable_can: int, can_k: int, args: dict) -> dict:
        params = lambda t, n: {"trainable": t, "total": n, "active": 1}  # noqa: E731
        return {
            "args": args,
            "lift": {"train": {"params": params(100, 100)}, "evaluate": _eval(50)},
            "can": {"train": {"params": params(trainable_can, 200), "args": args}, "evaluate": _eval(can_k)},
            "lift_after_can": {"evaluate": _eval(50)},
        }

    main, shared = tmp_path / "vision_lift.json", tmp_path / "vision_lift_shared.json"
    main.write_text(json.dumps(chain(60, 39, {"steps": "3000", "random_crop": "None"})))
    text = "\n".join(vision_section(main, shared))
    assert "Who owns" not in text  # no shared run yet
    shared_args = {
        "steps": "3000",
        "random_crop": "None",
        "shared_encoder": "True",
        "noise": "0.05",
        "jitter": "0.5",
    }
    shared.write_text(json.dumps(chain(50, 30, shared_args)))
    text = "\n".join(vision_section(main, shared))
    assert (
        "| own per task (default) | 100 of 100 (100.0%) | 1.00 [0.50, 0.90] n=50 | 60 of 200 (30.0%) |"
        in text
    )
    assert "| one shared, frozen after lift | 100 of 100 (100.0%) |" in text
    assert "| 50 of 200 (25.0%) | 0.60 [0.50, 0.90] n=50 |" in text
    assert "`python benchmarks/vision_lift.py --steps 3000 --shared-encoder`" in text
