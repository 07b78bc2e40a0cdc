"""Prints the arm commands and action chunks of a running daemon, and its roles' heartbeats.

    python examples/pull_actions.py --instance default --seconds 10
"""

import argparse
import time

from matching_client import Client, monotonic_nanos
from matching_client.wire import Role


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--instance", default="default")
    p.add_argument("--seconds", type=float, default=10.0)
    args = p.parse_args()
    client = Client(args.instance)
    commands, chunks = client.arm_commands(), client.action_chunks()
    end = time.monotonic() + args.seconds
    while time.monotonic() < end:
        for c in commands.receive():
            age_ms = (monotonic_nanos() - c.header.capture_stamp_nanos) / 1e6
            x, y, z = c.world_from_gripper[:3]
            print(f"command ep {c.episode_id} #{c.header.sequence}: gripper at ({x:.3f}, {y:.3f}, {z:.3f}) m, "
                  f"{'close' if c.gripper_close else 'open'}{', hold' if c.hold else ''}, {age_ms:.1f} ms from capture")
        for chunk in chunks.receive():
            print(f"chunk ep {chunk.episode_id}: {chunk.count} actions")
        for beat in client.status():
            if beat.header.sequence % 10 == 0:
                print(f"{Role.NAMES.get(beat.role, beat.role)} pid {beat.pid}: processed {beat.processed}, "
                      f"dropped {beat.dropped}")
        time.sleep(0.05)


if __name__ == "__main__":
    main()
