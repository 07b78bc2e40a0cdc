"""Pushes a demo to a running daemon and starts an episode with it.

    python examples/push_demo.py out/demo/data/demos/demo-0000000001.mcap --instance default

The file is a demo MCAP as the daemon persists it (``matchingd demo`` records one in the
simulator); without a file, a synthetic one-frame demo of a 6 cm box is pushed instead.
"""

import argparse

import numpy as np

from matching_client import Client, Frame, wire
from matching_client.cloud import camera_info, organized_cloud, pinhole_from_fovy


def synthetic_frame() -> Frame:
    """A 16×12 depth image of a flat 6 cm box top seen from 0.6 m above, as an organized cloud."""
    width, height = 16, 12
    k = pinhole_from_fovy(45.0, width, height)
    depth = np.full((height, width), 0.57)
    looking_down = np.diag([1.0, -1.0, -1.0])  # OpenCV camera axes: z down, x along the world's x
    cloud = organized_cloud(depth, k, looking_down, np.array([0.5, 0.0, 0.6]),
                            object_ids=np.full((height, width), wire.OBJECT_ID_FIRST))
    camera = camera_info(width, height, k, [0.5, 0.0, 0.6, 1.0, 0.0, 0.0, 0.0], 0)
    return Frame(np.array([0.35, 0.0, 0.35, 1.0, 0.0, 0.0, 0.0]), False, [camera], cloud)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("demo", nargs="?", help="a demo MCAP file")
    p.add_argument("--instance", default="default", help="the daemon's `instance` config key")
    p.add_argument("--demo-id", type=int, default=1)
    p.add_argument("--episode", type=int, help="start this episode with the demo")
    args = p.parse_args()
    client = Client(args.instance)
    ack = client.push_demo_file(args.demo_id, args.demo) if args.demo else client.push_demo(args.demo_id, [synthetic_frame()])
    print(f"demo {args.demo_id} persisted: {ack.frames_received} frames")
    if args.episode is not None:
        client.start_episode(args.episode, [args.demo_id])
        print(f"episode {args.episode} started")


if __name__ == "__main__":
    main()
