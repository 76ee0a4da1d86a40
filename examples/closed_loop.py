"""Drive a robosuite robot with a policy served over HTTP: the closed loop, end to end.

The robot (here the simulator, `sdp.sim.envs.make_env`) is on one side, the policy server on the
other (`sdp.client.Client.act`). Each control cycle sends the last To observations of the task's keys,
oldest first, gets an action chunk (Ta, Da) back, and executes all Ta actions before asking again,
exactly as the service's evaluate job does (`sdp.sim.evaluate`). Episode i uses the evaluator's env
seed, `episode_seed(seed, i)`, in an env built with construction seed `seed`, so the success rate
printed here estimates the same quantity as `sdp evaluate TASK --seed SEED` on the same placements.
(The diffusion noise differs: here each /act call is seeded from (episode seed, call index).)
A task that observes cameras (`cameras` in GET /tasks/{name}) gets their frames too: the env renders
them at the task's frame size (sdp.sim.cameras), and the client sends them as raw uint8 frames.

    sdp serve &                                    # a service with a trained `lift`
    python examples/closed_loop.py --task lift --episodes 10
    python examples/closed_loop.py --task lift --url http://gpu-box:8000 --episodes 50 --seed 1

Only the client side runs here: the robot needs httpx, numpy and robosuite, not torch.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections import deque

import numpy as np

from sdp.client import Client, ClientError
from sdp.data.types import camera_of, canonical_obs_key, is_image_key
from sdp.seeding import episode_seed
from sdp.sim.cameras import Cameras
from sdp.sim.envs import make_env, sim_task
from sdp.sim.stats import wilson_interval


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0] + " Prints each episode's outcome and the success rate "
        "with its Wilson 95% interval.",
        epilog="Example: python examples/closed_loop.py --task lift --episodes 10 --url http://127.0.0.1:8000",
    )
    parser.add_argument("--task", required=True, help="Registered task to run, e.g. lift (required).")
    parser.add_argument(
        "--env",
        default=None,
        help="Simulated robot: short task name (lift, can, square, stack) or robosuite env name. "
        "Default: the env the task was trained for.",
    )
    parser.add_argument("--episodes", "-n", type=int, default=10, help="Episodes to run (default: 10).")
    parser.add_argument(
        "--seed",
        type=int,
        default=0,
        help="Seed of the run: the same placements as `sdp evaluate --seed` (default: 0).",
    )
    parser.add_argument(
        "--max-steps", type=int, default=None, help="Step cap per episode (default: the task's own cap)."
    )
    parser.add_argument(
        "--url", default=None, help="The sdp service (default: $SDP_URL, else http://127.0.0.1:8000)."
    )
    parser.add_argument(
        "--token", default=None, help="API token, if the service protects /act (default: $SDP_TOKEN)."
    )
    parser.add_argument("--quiet", "-q", action="store_true", help="Print only the final success line.")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes must be at least 1")
    if args.max_steps is not None and args.max_steps < 1:
        parser.error("--max-steps must be at least 1")
    return args


def frame(key: str, value: np.ndarray) -> np.ndarray:
    """A camera frame stays uint8 (H, W, 3); any other key is float32 (D,)."""
    return np.asarray(value, np.uint8) if is_image_key(key) else np.asarray(value, np.float32)


def run_episode(
    client: Client,
    task: str,
    env,  # noqa: ANN001 - sdp.sim.envs.SimEnv (robosuite imported lazily)
    keys: list[str],
    n_obs: int,
    ep_seed: int,
    max_steps: int,
    latencies: list[float],
) -> tuple[bool, int]:
    """One episode: reset with `ep_seed`, then act chunk by chunk. Returns (success, steps)."""
    obs = env.reset(ep_seed)
    obs = {canonical_obs_key(k): v for k, v in obs.items()}
    # at an episode's start the first frame stands for the whole history, as in the evaluator
    history = {k: deque([frame(k, obs[k])] * n_obs, maxlen=n_obs) for k in keys}
    steps, success, call = 0, False, 0
    while steps < max_steps and not success:
        frames = {k: np.stack(history[k]) for k in keys}  # key -> (To, D)
        t0 = time.perf_counter()
        chunk = client.act(task, frames, seed=episode_seed(ep_seed, call))  # (Ta, Da)
        latencies.append(time.perf_counter() - t0)
        call += 1
        for action in chunk:
            obs, _, success = env.step(action)
            steps += 1
            for k in keys:
                history[k].append(frame(k, obs[k]))
            if success or steps >= max_steps:
                break
    return success, steps


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    # robosuite warns at import about optional extras (private macros, robosuite_models, mink)
    logging.getLogger("robosuite_logs").addFilter(lambda record: record.levelno >= logging.ERROR)
    with Client(args.url, args.token) as client:
        try:
            info = client.task(args.task)
        except ClientError as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
        env_name = args.env or info.get("env") or args.task
        try:
            spec = sim_task(env_name)
        except ValueError:
            print(
                f"error: {env_name!r} is not a simulated task here (lift, can, square, stack or their "
                "robosuite names); pass --env",
                file=sys.stderr,
            )
            return 1
        cameras = info.get("cameras") or {}  # camera key -> [H, W]
        keys = [canonical_obs_key(k) for k in info["obs_keys"]] + list(cameras)
        n_obs = int(info.get("n_obs_steps") or 2)
        max_steps = int(args.max_steps or spec.max_steps)
        if not args.quiet:
            print(
                f"{args.task} v{info['version']} on {spec.env_name} via {client.url}: "
                f"To={n_obs}, Ta={info.get('n_action_steps')}, keys {', '.join(keys)}"
            )
        cams = None
        if cameras:  # the task's cameras at its frame size (all of a task's cameras share one)
            h, w = next(iter(cameras.values()))
            cams = Cameras(tuple(camera_of(k) for k in cameras), int(h), int(w))
        env = make_env(spec.name, args.seed, cameras=cams)  # construction seed, as the evaluator's
        latencies: list[float] = []
        successes = 0
        try:
            for i in range(args.episodes):
                ep_seed = episode_seed(args.seed, i)
                t0 = time.perf_counter()
                try:
                    ok, steps = run_episode(
                        client, args.task, env, keys, n_obs, ep_seed, max_steps, latencies
                    )
                except ClientError as e:
                    print(f"error: episode {i}: {e}", file=sys.stderr)
                    return 1
                successes += ok
                if not args.quiet:
                    outcome = "success" if ok else "failure"
                    print(
                        f"episode {i + 1}/{args.episodes} (env seed {ep_seed}): {outcome} after {steps} "
                        f"steps, {time.perf_counter() - t0:.1f} s"
                    )
        finally:
            env.close()
    low, high = wilson_interval(successes, args.episodes)
    lat = np.asarray(latencies) * 1000
    print(
        f"{args.task}: success rate {100 * successes / args.episodes:.1f}% ({successes}/{args.episodes} "
        f"episodes), 95% interval {100 * low:.1f}-{100 * high:.1f}%; /act latency median "
        f"{np.median(lat):.1f} ms, p95 {np.percentile(lat, 95):.1f} ms over {lat.size} calls"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
