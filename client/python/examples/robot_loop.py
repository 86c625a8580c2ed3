"""The loop a robot's node runs: capture a frame, ask the shared map where it is, act on it.

    python3 client/python/examples/robot_loop.py --server 127.0.0.1:7878 --map campus FRAME_DIR

Frames come from a folder here (in file-name order) to stand in for a camera driver; a ROS node
would call `locate` from its image callback instead. Sequence queries (the last 5 frames) make
one dark or blurred frame harmless, and each frame is uploaded and described once. Where the
server's model is calibrated, the answer's confidence decides (its `accept`: the model's threshold
for 99% precision); otherwise a sequence_score below --accept.
"""

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
import revisit  # noqa: E402


def frames_from(folder):
    for name in sorted(os.listdir(folder)):
        if name.lower().endswith((".jpg", ".jpeg", ".png")):
            with open(os.path.join(folder, name), "rb") as f:
                yield name, f.read()


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--server", default=os.environ.get("REVISIT_SERVER", "127.0.0.1:7878"))
    p.add_argument("--token", default=os.environ.get("REVISIT_TOKEN"))
    p.add_argument("--map", required=True)
    p.add_argument("--window", type=int, default=5, help="frames per sequence query")
    p.add_argument("--accept", type=float, default=-1.5,
                   help="without a calibrated confidence: act only on a sequence_score below this")
    p.add_argument("frames")
    a = p.parse_args()
    client = revisit.Client(a.server, token=a.token)
    window = revisit.SequenceWindow(client, a.map, frames=a.window, k=3)
    for name, jpeg in frames_from(a.frames):                 # 1. capture
        t0 = time.monotonic()
        try:
            candidates = window.push(jpeg)                   # 2. where am I?
        except revisit.Overloaded:
            continue                                         # skip a frame rather than fall behind
        except revisit.BadImage as e:
            print(f"{name}: camera frame rejected: {e}")
            continue
        ms = (time.monotonic() - t0) * 1000
        best = candidates[0] if candidates else None
        sure = best and (best["accept"] if "confidence" in best else best["sequence_score"] < a.accept)
        if sure:                                             # 3. act: here, report the place
            confidence = f", confidence {best['confidence']:.3f}" if "confidence" in best else ""
            print(f"{name}: at {best['traversal']}/{best['seq']} ({best['name']}), "
                  f"score {best['sequence_score']:.2f}{confidence}, {best['velocity']:.2f} places/frame, {ms:.0f} ms")
        else:
            print(f"{name}: not sure where I am ({ms:.0f} ms)")


if __name__ == "__main__":
    main()
