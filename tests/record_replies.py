#!/usr/bin/env python3
"""Records the JSON header of a real reply of every message type into tests/data/replies/: a
revisitd (the built one) with the shipped model and a fresh SQLite database, fed synthetic images
only (client/python/tests/conftest.py's place_image). Frames are written and read here, byte for
byte, not with either client, so that the files are what the server sent, unparsed.

Regenerate: /usr/bin/python3 tests/record_replies.py [build/server/revisitd]   (then commit the folder)

The committed files came from revisitd as of 28dabdf, whose request handler still wrote each reply
by hand: the tests compare proto's ToJson and FromJson with what that server sent.

Each reply is one file, its header exactly as received (plus a newline); index.json lists them
in order with their message, the request header sent, the reply's frame type and body size.
tests/reply_json_test.cc and client/python/tests/test_recorded_replies.py read them back, and
apply damaged.json's changes (written by hand: a JSON Patch per case, and the error both readers
must give). After a new recording, check that damaged.json's paths still exist in the files.
"""

import json
import os
import pathlib
import socket
import sqlite3
import struct
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
OUT = ROOT / "tests" / "data" / "replies"
sys.path.insert(0, str(ROOT / "client" / "python" / "tests"))
from conftest import Revisitd, place_image  # noqa: E402  (the Python tests' synthetic images and server start)

FRAME = struct.Struct(">4sBBHIII")  # magic, version, type, flags, request id, header length, body length
TYPES = {"hello": 0x01, "create_map": 0x02, "list_maps": 0x03, "map_info": 0x04, "delete_map": 0x05, "upload": 0x06,
         "query": 0x07, "describe": 0x08, "stats": 0x09, "delete_places": 0x0A, "query_sequence": 0x0B,
         "redescribe_map": 0x0C}
ERROR = 0x7F


class Wire:
    """One connection, one request at a time; replies are kept raw."""

    def __init__(self, address, recorded):
        host, port = address.rsplit(":", 1)
        self.sock = socket.create_connection((host, int(port)), timeout=60)
        self.next_id = 1
        self.recorded = recorded  # index.json's entries

    def _read(self, n):
        data = bytearray()
        while len(data) < n:
            chunk = self.sock.recv(n - len(data))
            if not chunk:
                raise ConnectionError("revisitd closed the connection")
            data += chunk
        return bytes(data)

    def call(self, message, header, body=b"", record=None, expect_error=False):
        """Sends `message`; returns (header as parsed, raw header, body). With `record`, writes
        the raw header to OUT/<record>.json."""
        raw = json.dumps(header, separators=(",", ":")).encode()
        rid, self.next_id = self.next_id, self.next_id + 1
        self.sock.sendall(FRAME.pack(b"RVST", 1, TYPES[message], 0, rid, len(raw), len(body)) + raw + body)
        magic, _version, msg_type, _flags, got_id, hlen, blen = FRAME.unpack(self._read(FRAME.size))
        reply_raw, reply_body = self._read(hlen), self._read(blen)
        assert magic == b"RVST" and got_id == rid, (magic, got_id, rid)
        reply = json.loads(reply_raw) if reply_raw else {}
        if (msg_type == ERROR) != expect_error:
            raise RuntimeError(f"{message} {header}: answered 0x{msg_type:02x} {reply}")
        if record:
            (OUT / f"{record}.json").write_bytes(reply_raw + b"\n")
            self.recorded.append({"file": f"{record}.json", "message": "error" if msg_type == ERROR else message,
                                  "request": header, "reply_type": f"0x{msg_type:02x}", "body_bytes": blen})
        return reply, reply_raw, reply_body


def main():
    if len(sys.argv) > 1:
        os.environ["REVISITD"] = str(pathlib.Path(sys.argv[1]).resolve())
    os.environ.setdefault("REVISITD", str(ROOT / "build" / "server" / "revisitd"))
    OUT.mkdir(parents=True, exist_ok=True)
    index = OUT / "index.json"
    if index.exists():  # the last recording's files (damaged.json is written by hand, and stays)
        for entry in json.loads(index.read_text()):
            (OUT / entry["file"]).unlink(missing_ok=True)
    recorded = []
    with tempfile.TemporaryDirectory(prefix="record_replies") as work:
        work = pathlib.Path(work)
        # First run: a map that keeps its images, made by "another model" once the server stops.
        server = Revisitd(work)  # the shipped model, SQLite in `work`, port 0
        try:
            w = Wire(server.address, recorded)
            w.call("create_map", {"map": "kept", "keep_images": True}, record="create_map_keep_images")
            for seq in range(3):
                w.call("upload", {"map": "kept", "traversal": "day", "seq": seq, "name": f"k{seq}.png"},
                       place_image(100 + seq))
        finally:
            server.stop()
        db = sqlite3.connect(work / "revisit.db")
        with db:
            db.execute("UPDATE maps SET model_identity = '0123456789abcdef' WHERE name = 'kept'")
        db.close()
        server = Revisitd(work)  # the same database again
        try:
            record(Wire(server.address, recorded))
        finally:
            server.stop()
    (OUT / "index.json").write_text(json.dumps(recorded, indent=1) + "\n")
    print(f"{len(recorded)} replies in {OUT}")


def record(w):
    w.call("hello", {"client": "record_replies", "protocol": 1}, record="hello")
    w.call("create_map", {"map": "campus"}, record="create_map")

    # "campus": 12 places in traversal "day", every one with meta and odd ones with a timestamp,
    # and 4 in "night" (revisits of day's first 4).
    def upload(traversal, seq, image, record=None):
        h = {"map": "campus", "traversal": traversal, "seq": seq, "name": f"{traversal}_{seq:03d}.png",
             "meta": {"x": seq * 1.5, "y": -2.0 * seq, "floor": seq % 3}}
        if seq % 2:
            h["timestamp"] = 1.7e9 + seq + 0.25
        return w.call("upload", h, image, record=record)

    for seq in range(12):
        upload("day", seq, place_image(seq), record="upload" if seq == 1 else None)
    upload("day", 1, place_image(1), record="upload_duplicate")  # the same seq and bytes again
    for seq in range(4):
        upload("night", seq, place_image(seq, noise=1))

    w.call("list_maps", {}, record="list_maps")  # "kept" is not the running model's
    w.call("map_info", {"map": "campus"}, record="map_info")
    w.call("map_info", {"map": "kept"}, record="map_info_model_mismatch")
    w.call("redescribe_map", {"map": "kept"}, record="redescribe_map")
    for _ in range(600):
        info, _, _ = w.call("map_info", {"map": "kept"})
        if info.get("redescribe", {}).get("state") != "running":
            break
        time.sleep(0.05)
    w.call("map_info", {"map": "kept"}, record="map_info_keep_images")

    query = {"map": "campus", "k": 5, "exclude_traversals": ["night"]}
    reply, _, _ = w.call("query", query, place_image(2, noise=2), record="query")
    if "confidence" not in reply:
        print("note: the re-ranked query has no confidence (the model's sidecar gives none)", file=sys.stderr)
    _, _, descriptor = w.call("describe", {}, place_image(3, noise=3), record="describe")
    w.call("query", {**query, "descriptor": True}, descriptor, record="query_descriptor")

    frames = [place_image(seq, noise=4) for seq in (4, 5, 6)]
    sequence = {"map": "campus", "k": 3, "velocity": [0.5, 2.0], "exclude_traversals": ["night"],
                "frames": [{"type": "image", "bytes": len(f)} for f in frames]}
    w.call("query_sequence", {**sequence, "second_stage": True}, b"".join(frames),
           record="query_sequence_second_stage")
    w.call("query_sequence", sequence, b"".join(frames), record="query_sequence")

    w.call("delete_places", {"map": "campus", "traversal": "night"}, record="delete_places")
    w.call("map_info", {"map": "no_such_map"}, record="error", expect_error=True)
    w.call("delete_map", {"map": "kept"}, record="delete_map")
    w.call("stats", {}, record="stats")


if __name__ == "__main__":
    main()
