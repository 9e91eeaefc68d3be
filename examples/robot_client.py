"""A robot-side program talking to `mvd-cluster serve`: copy it and replace `read_cameras`.

    mvd-cluster serve runs/reach1 --listen tcp/0.0.0.0:7448          # on the policy machine
    python examples/robot_client.py --connect tcp/POLICY_HOST:7448 --run reach1 \\
        --cameras first_person+third_person_side --size 84

Each step it sends the frames of the cameras that delivered one (any subset of the training
cameras: a camera that stopped working is simply left out) and prints the action. It needs
numpy, eclipse-zenoh and the `protocol` package only (no torch). Frames are uint8
(3 * frame_stack, H, W), the frame stack oldest first, as the policy was trained on.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout

from protocol.policy_client import (
    PolicyClient,
    PolicyReplyError,
    PolicyTimeoutError,
)
from protocol.zenoh_transport import ZenohSettings


def read_cameras(cameras: list[str], step: int, size: int, stack: int) -> dict[str, np.ndarray]:
    """Stand-in for the robot's camera drivers: a moving square per camera. Return only the
    cameras that delivered a frame this step."""
    frames = {}
    for k, cam in enumerate(cameras):
        img = np.full((3 * stack, size, size), 40 + 60 * k, np.uint8)
        x = (4 * step + 7 * k) % max(1, size - size // 4)
        img[:, size // 3 : size // 3 + size // 4, x : x + size // 4] = 220
        frames[cam] = img
    return frames


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", default="tcp/127.0.0.1:7448", help="the policy server endpoint")
    ap.add_argument("--run", required=True, help="run id the server serves (its --run)")
    ap.add_argument("--cameras", required=True, help="cameras this robot has: a camera set, a+b")
    ap.add_argument("--size", type=int, default=84, help="image side in pixels")
    ap.add_argument("--stack", type=int, default=1, help="frames stacked per camera")
    ap.add_argument("--proprio-dim", type=int, default=0, help="proprio size (0: none)")
    ap.add_argument("--steps", type=int, default=10, help="requests to send")
    ap.add_argument("--mode", default="client", choices=("client", "peer"), help="zenoh mode")
    args = ap.parse_args()
    cameras = [c for c in args.cameras.replace(",", "+").split("+") if c]  # a+b (or a,b)
    settings = ZenohSettings(mode=args.mode, connect=(args.connect,))
    try:
        client = PolicyClient(settings, args.run)
    except RuntimeError as e:  # nothing listens there: one line, not a traceback
        reason = str(e).split(" at /", 1)[0].split(": ", 1)[-1].strip()
        print(
            f"cannot reach the policy server at {args.connect} ({reason}); check that "
            "`mvd-cluster serve` runs there and its --listen matches --connect",
            file=sys.stderr,
        )
        return 1
    with client as policy:
        if not policy.wait_for_server(10.0):
            print(
                f"no policy server for run {args.run!r} at {args.connect}: check the server's "
                "run id (its --run, printed when it starts)",
                file=sys.stderr,
            )
            return 1
        for step in range(args.steps):
            frames = read_cameras(cameras, step, args.size, args.stack)
            proprio = np.zeros(args.proprio_dim, np.float32) if args.proprio_dim else None
            t0 = time.perf_counter()
            try:
                reply = policy.act(frames, proprio, timeout=2.0)
            except PolicyReplyError as e:  # a bad request: fix the shapes / cameras
                print(f"step {step}: rejected: {e.reply.error}", file=sys.stderr)
                return 2
            except PolicyTimeoutError as e:  # the server is gone: stop the robot safely
                print(f"step {step}: {e}", file=sys.stderr)
                return 1
            ms = (time.perf_counter() - t0) * 1e3
            action = np.array2string(reply.action, precision=3)
            print(
                f"step {step}: action {action} (policy v{reply.policy_version}, cameras "
                f"{'+'.join(reply.cameras_used)}, {ms:.1f} ms)"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
