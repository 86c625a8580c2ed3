"""A real revisitd for the tests: the binary built in build/ (or $REVISITD), port 0, a fresh
database, the shipped model; its port read from its log."""

import json
import os
import pathlib
import random
import re
import shutil
import struct
import subprocess
import sys
import time
import zlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[3]
try:  # the installed package (run_tests.sh installs it first), else the source tree
    import revisit  # noqa: F401
except ImportError:
    sys.path.insert(0, str(ROOT / "client" / "python"))


def png(width, height, pixel):
    """A PNG (standard library only): pixel(x, y) -> (r, g, b)."""
    rows = b"".join(b"\x00" + bytes(c for x in range(width) for c in pixel(x, y)) for y in range(height))

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)) +
            chunk(b"IDAT", zlib.compress(rows, 6)) + chunk(b"IEND", b""))


def place_image(seed, noise=0):
    """A synthetic place: random rectangles on a gradient, deterministic per seed; `noise`
    re-renders it with brightness jitter, as a revisit under other light."""
    rng = random.Random(seed * 7919 + 13)
    base = [rng.randrange(256) for _ in range(3)]
    rects = [(rng.randrange(160), rng.randrange(120), rng.randrange(10, 70), rng.randrange(10, 50),
              [rng.randrange(256) for _ in range(3)]) for _ in range(12)]
    jitter = random.Random(noise)
    gain = 1.0 if noise == 0 else 0.85

    def pixel(x, y):
        c = [b * (1 - y / 240) for b in base]
        for rx, ry, rw, rh, col in rects:
            if rx <= x < rx + rw and ry <= y < ry + rh:
                c = col
        return [max(0, min(255, int(v * gain + (jitter.randint(-6, 6) if noise else 0)))) for v in c]

    return png(160, 120, pixel)


# The acceptance threshold of calibrated_model's confidence blocks, as the server reads it (float32).
ACCEPT_AT = struct.unpack("<f", struct.pack("<f", 0.9))[0]


def calibrated_model(folder):
    """A copy of the shipped model in `folder` whose sidecar has a "confidence" block (as
    tests/test_server.h's CalibratedModel: p = sigmoid(-6 - best + margin), accepted from 0.9) for
    the server's default shortlists; the same model identity. Returns the .onnx path."""
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(ROOT / "models" / "default.onnx", folder / "m.onnx")
    side = json.loads((ROOT / "models" / "default.json").read_text())

    def block(shortlist):
        return {"bias": -6.0, "weights": {"best": -1.0, "margin": 1.0}, "accept": ACCEPT_AT, "shortlist": shortlist,
                "weight": 1.0, "note": "a test's calibration, not a fitted one"}

    side["confidence"] = {"single": block(100), "sequence": block(50)}
    (folder / "m.json").write_text(json.dumps(side))
    return folder / "m.onnx"


class Revisitd:
    """A running revisitd; `address` is HOST:PORT. `model`: its --model (default the shipped one)."""

    def __init__(self, work, extra_args=(), model=None):
        binary = os.environ.get("REVISITD", str(ROOT / "build" / "server" / "revisitd"))
        if not os.path.exists(binary):
            message = f"no revisitd at {binary}: build first (deploy/build.sh)"
            if os.environ.get("REVISIT_REQUIRE_SERVER"):
                pytest.fail(message)
            pytest.skip(message)
        self.log_path = work / "revisitd.log"
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen([binary, "--listen", "127.0.0.1:0", "--db", str(work / "revisit.db"), "--model",
                                      str(model or ROOT / "models" / "default.onnx"), "--index-save-interval", "0",
                                      *extra_args], stdout=self._log, stderr=subprocess.STDOUT)
        port = None
        for _ in range(600):
            text = self.log_path.read_text()
            m = re.search(r"listening on 127\.0\.0\.1:(\d+)", text)
            if m:
                port = int(m.group(1))
                break
            if self.proc.poll() is not None:
                pytest.fail("revisitd exited at start:\n" + text)
            time.sleep(0.05)
        assert port, "revisitd did not start"
        self.address = f"127.0.0.1:{port}"

    def stop(self):
        self.proc.terminate()
        self.proc.wait(timeout=30)
        self._log.close()


@pytest.fixture(scope="session")
def server(tmp_path_factory):
    d = Revisitd(tmp_path_factory.mktemp("revisitd"))
    yield d.address
    d.stop()
