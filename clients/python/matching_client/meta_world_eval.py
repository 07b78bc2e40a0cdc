"""Runs N episodes of a Meta-World ML45 train task through matchingd with 1 or 2 demos recorded
from the task's scripted expert, and prints the success rate.

    matching-metaworld --task pick-place-v3 --episodes 10 --demos 1
    matching-metaworld --task pick-place-v3 --policy learned

Demos come from train variants 0 (and 1) of the task, episodes from variants 10, 11, …, so every
episode's objects and goal are placed anew. The daemon (matcher, policy and planner roles) is
started by this command on a generated config; ML45's test tasks are refused (held out).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from .client import Client, Frame
from .daemon import Daemon
from .progress import episode_progress
from .meta_world import (
    DEFAULT_CAMERAS,
    MetaWorldScene,
    action_from_command,
    expert,
    make_env,
    set_variant,
    workspace,
)

FIRST_EPISODE_VARIANT = 10
"""Episodes use train variants from here on; demos use variants below it."""


def record_demo(env: Any, scene: MetaWorldScene, task: str, variant: int, every: int,
                max_steps: int) -> tuple[list[Frame], int]:
    """Runs the scripted expert on ``variant``; returns its frames (every ``every`` steps, at
    gripper changes and at success) and the steps it took. Raises ``RuntimeError`` when the expert
    fails."""
    set_variant(env, task, variant)
    obs, _ = env.reset()
    policy = expert(task)
    frames = [scene.frame()]
    closed = scene.gripper_closed()
    for step in range(1, max_steps + 1):
        obs, _, _, _, info = env.step(np.clip(policy.get_action(obs), -1.0, 1.0))
        changed = scene.gripper_closed() != closed
        closed = scene.gripper_closed()
        done = info["success"] > 0
        if step % every == 0 or changed or done:
            frame = scene.frame()
            frame.stamp_nanos = step * 12_500_000  # Meta-World steps are 12.5 ms of sim time
            frames.append(frame)
        if done:
            frames[0].stamp_nanos = 0
            return frames, step
    raise RuntimeError(f"the scripted expert did not solve {task} variant {variant} in {max_steps} steps")


def run_episode(client: Client, env: Any, scene: MetaWorldScene, task: str, episode_id: int,
                demo_ids: list[int], variant: int, max_steps: int, frame_every: int,
                step_period_s: float) -> dict[str, Any]:
    """One closed-loop episode; returns its record (success, steps, seconds)."""
    set_variant(env, task, variant)
    env.reset()
    commands = client.arm_commands()
    client.start_episode(episode_id, demo_ids)
    started = time.monotonic()
    command = None
    success, steps = False, 0
    try:
        for steps in range(1, max_steps + 1):
            tick = time.monotonic()
            client.publish_robot_state(scene.world_from_gripper(), scene.gripper_closed())
            if steps % frame_every == 1 or frame_every == 1:
                client.publish_scene_frame(scene.frame())
            for c in commands.receive():
                if c.episode_id == episode_id:
                    command = c
            action = (action_from_command(command, scene.tcp_in_world()) if command is not None
                      else np.array([0.0, 0.0, 0.0, -1.0]))
            _, _, _, truncated, info = env.step(action)
            if info["success"] > 0:
                success = True
                break
            if truncated:
                break
            time.sleep(max(0.0, step_period_s - (time.monotonic() - tick)))
    finally:
        client.stop_episode(episode_id)
    return {"episode": episode_id, "variant": variant, "success": success, "steps": steps,
            "seconds": round(time.monotonic() - started, 1)}


def main(argv: list[str] | None = None) -> int:
    """The command line (``matching-metaworld --help``)."""
    p = argparse.ArgumentParser(prog="matching-metaworld", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, help="an ML45 train task, e.g. pick-place-v3")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--demos", type=int, choices=(1, 2), default=1)
    p.add_argument("--policy", choices=("retarget", "learned"), default="retarget",
                   help="retarget (the baseline, default) or learned (the diffusion policy)")
    p.add_argument("--checkpoint", help="the learned policy's checkpoint (implies --policy learned; "
                   "default: the one built into matchingd)")
    p.add_argument("--matchingd", help="the matchingd binary (default: $MATCHINGD, the PATH, target/)")
    p.add_argument("--max-steps", type=int, default=500, help="steps per episode (Meta-World's limit is 500)")
    p.add_argument("--frame-every", type=int, default=5, help="a scene frame every this many steps")
    p.add_argument("--step-period-ms", type=float, default=30.0, help="wall time per step at least")
    p.add_argument("--demo-every", type=int, default=4, help="a demo frame every this many expert steps")
    p.add_argument("--size", type=int, default=128, help="image width and height of each camera, pixels")
    p.add_argument("--cameras", default=",".join(DEFAULT_CAMERAS))
    p.add_argument("--max-speed", type=float, default=0.1, help="the planner's gripper speed limit, m/s")
    p.add_argument("--out", type=Path, help="write results.json here")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error("--episodes must be at least 1")

    try:
        env = make_env(args.task, 0)
    except ValueError as e:
        p.error(str(e))
    env.max_path_length = max(env.max_path_length, args.max_steps)
    scene = MetaWorldScene(env, cameras=args.cameras.split(","), width=args.size, height=args.size)
    low, high = workspace(env)
    sections: dict[str, dict[str, Any]] = {
        "planner": {"max-speed-m-s": args.max_speed, "workspace-min": low, "workspace-max": high}
    }
    learned = args.policy == "learned" or args.checkpoint is not None
    sections["policy"] = {"kind": "learned" if learned else "retarget"}
    if args.checkpoint:
        sections["policy"]["checkpoint"] = str(Path(args.checkpoint).resolve())
    work = args.out / "daemon" if args.out else None
    daemon = Daemon(sections=sections, matchingd=args.matchingd, work_dir=work)
    policy = (f"checkpoint {args.checkpoint}" if args.checkpoint else "built-in checkpoint") if learned \
        else "retargeting baseline"
    print(f"{args.task}: {args.episodes} episodes, {args.demos} demo(s), {policy}", flush=True)
    records = []
    with daemon as client:
        demo_ids = []
        for d in range(args.demos):
            frames, steps = record_demo(env, scene, args.task, d, args.demo_every, 500)
            client.push_demo(d + 1, frames)
            demo_ids.append(d + 1)
            print(f"  demo {d + 1}: variant {d}, {steps} expert steps, {len(frames)} frames pushed", flush=True)
        started = time.monotonic()
        for i in range(args.episodes):
            record = run_episode(client, env, scene, args.task, i + 1, demo_ids, FIRST_EPISODE_VARIANT + i,
                                 args.max_steps, args.frame_every, args.step_period_ms / 1000.0)
            records.append(record)
            print(f"  episode {i + 1}/{args.episodes}: variant {record['variant']}, "
                  f"{'success' if record['success'] else 'failure'} after {record['steps']} steps "
                  f"({record['seconds']} s); "
                  f"{episode_progress(i + 1, args.episodes, sum(r['success'] for r in records), time.monotonic() - started)}",
                  flush=True)
    scene.close()
    successes = sum(r["success"] for r in records)
    print(f"{args.task}: success {successes}/{len(records)} = {successes / len(records):.0%} ({policy})")
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "results.json").write_text(json.dumps(
            {"task": args.task, "demos": args.demos, "policy": policy, "episodes": records,
             "success_rate": successes / len(records)}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
