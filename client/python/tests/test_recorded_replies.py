"""The replies a real revisitd sent (tests/data/replies/, recorded by tests/record_replies.py), read
with the Python client's typed replies (revisit.replies) exactly as tests/reply_json_test.cc reads
them with proto's FromJson: every recorded field is read (writing the parsed reply again gives the
recorded JSON exactly, under the protocol's names), and a damaged reply (damaged.json) is refused
naming the field in the same words as the C++ reader. No revisitd needed."""

import copy
import json
import pathlib

import pytest

import revisit
from revisit import replies
from revisit.client import (CREATE_MAP, DELETE_MAP, DELETE_PLACES, DESCRIBE, HELLO, LIST_MAPS, MAP_INFO,
                            QUERY, QUERY_SEQUENCE, REDESCRIBE_MAP, STATS, UPLOAD)

from conftest import ROOT
from hostile import ERROR, RESPONSE, HostileServer

DATA = ROOT / "tests" / "data" / "replies"
INDEX = json.loads((DATA / "index.json").read_text())
DAMAGED = json.loads((DATA / "damaged.json").read_text())
MESSAGE_OF = {entry["file"]: entry["message"] for entry in INDEX}


def recorded(file):
    return json.loads((DATA / file).read_text())


def same_json(a, b, path="") -> None:
    """a == b as JSON values, exactly: a boolean is no number, 1 (an integer) is not 1.0."""
    assert type(a) is type(b), f"{path or 'the reply'}: {a!r} is a {type(a).__name__}, not a {type(b).__name__}"
    if isinstance(a, dict):
        assert sorted(a) == sorted(b), f"{path or 'the reply'}: fields {sorted(a)}, recorded {sorted(b)}"
        for key in a:
            same_json(a[key], b[key], f"{path}.{key}" if path else key)
    elif isinstance(a, list):
        assert len(a) == len(b), f"{path}: {len(a)} elements, recorded {len(b)}"
        for i, (x, y) in enumerate(zip(a, b)):
            same_json(x, y, f"{path}[{i}]")
    else:
        assert a == b, f"{path}: {a!r}, recorded {b!r}"


@pytest.mark.parametrize("entry", INDEX, ids=[e["file"] for e in INDEX])
def test_a_recorded_reply_reads_and_writes_again_exactly(entry):
    header = recorded(entry["file"])
    reply = replies.parse_reply(entry["message"], copy.deepcopy(header))
    assert type(reply) is replies.REPLIES[entry["message"]]
    same_json(reply.to_json(), header)
    # The recorded text itself, as the server wrote it (compact, keys sorted): what the C++ test checks too.
    text = (DATA / entry["file"]).read_text().rstrip("\n")
    assert json.dumps(reply.to_json(), separators=(",", ":"), sort_keys=True, ensure_ascii=False) == text


def test_every_message_has_a_recorded_reply():
    assert {e["message"] for e in INDEX} == set(replies.REPLIES)


def apply_patch(doc, patch):
    """JSON Patch (RFC 6902) remove / replace / add, as nlohmann's json::patch applies them."""
    for op in patch:
        *parents, last = [p.replace("~1", "/").replace("~0", "~") for p in op["path"].split("/")[1:]]
        target = doc
        for p in parents:
            target = target[int(p)] if isinstance(target, list) else target[p]
        key = int(last) if isinstance(target, list) else last
        if op["op"] == "remove":
            del target[key]
        elif op["op"] == "replace":
            target[key] = op["value"]
        elif op["op"] == "add":
            if isinstance(target, list):
                target.insert(key, op["value"])
            else:
                target[key] = op["value"]
        else:
            raise ValueError(op)
    return doc


@pytest.mark.parametrize("case", DAMAGED, ids=[f"{c['file']} {c['patch'][0]['path']}" for c in DAMAGED])
def test_a_damaged_reply_is_named_as_the_cpp_reader_names_it(case):
    message = MESSAGE_OF[case["file"]]
    damaged = apply_patch(recorded(case["file"]), case["patch"])
    with pytest.raises(revisit.ProtocolError) as e:
        replies.parse_reply(message, damaged)
    assert e.value.code == "protocol_error"
    assert str(e.value) == f"malformed {message} reply from the server: {case['error']}"


def test_a_reply_that_is_no_object_is_named_as_the_cpp_reader_names_it():
    for cls in replies.REPLIES.values():
        with pytest.raises(revisit.ProtocolError, match="the reply is not an object"):
            cls.from_json([])


# ---- the client's calls on the recorded replies ----------------------------------------------

TYPES = {"hello": HELLO, "create_map": CREATE_MAP, "list_maps": LIST_MAPS, "map_info": MAP_INFO,
         "delete_map": DELETE_MAP, "upload": UPLOAD, "query": QUERY, "describe": DESCRIBE, "stats": STATS,
         "delete_places": DELETE_PLACES, "query_sequence": QUERY_SEQUENCE, "redescribe_map": REDESCRIBE_MAP}


def serving(entry):
    """A stand-in server answering every request with the recorded reply (and a body of its size)."""
    header, body = recorded(entry["file"]), bytes(entry["body_bytes"])
    msg_type = ERROR if entry["message"] == "error" else TYPES[entry["message"]] | RESPONSE

    def script(peer):
        while True:
            request = peer.read_request()
            peer.send_frame(msg_type, request.id, header, body)

    return HostileServer(script)


def with_confidence(candidates, header):
    if "confidence" in header:
        candidates[0] = dict(candidates[0], confidence=header["confidence"], accept=header["accept"])
    return candidates


CALLS = {  # message -> (the call, what it returns for the recorded header h)
    "hello": (lambda c: c.hello(), lambda h: h),
    "create_map": (lambda c: c.create_map("campus"), lambda h: None),
    "list_maps": (lambda c: c.list_maps(), lambda h: h["maps"]),
    "map_info": (lambda c: c.map_info("campus"), lambda h: h),
    "delete_map": (lambda c: c.delete_map("campus"), lambda h: None),
    "upload": (lambda c: c.upload("campus", "day", b"image", seq=1), lambda h: h),
    "query": (lambda c: c.query("campus", b"image"),
              lambda h: with_confidence([dict(x, reranked=h["reranked"]) for x in h["candidates"]], h)),
    "describe": (lambda c: len(c.describe(b"image")), lambda h: h["dim"]),
    "stats": (lambda c: c.stats(), lambda h: h),
    "delete_places": (lambda c: c.delete_places("campus", "night"), lambda h: h["deleted"]),
    "redescribe_map": (lambda c: c.redescribe_map("kept"), lambda h: h["total"]),
}


@pytest.mark.parametrize("entry", INDEX, ids=[e["file"] for e in INDEX])
def test_the_clients_calls_return_the_recorded_fields(entry):
    header = recorded(entry["file"])
    server = serving(entry)
    try:
        with revisit.Client(server.address, timeout=10) as client:
            message = entry["message"]
            if message == "error":
                with pytest.raises(revisit.error_class(header["code"]), match=header["message"]):
                    client.map_info("no_such_map")
            elif message == "query_sequence":
                result = client.query_sequence("campus", [b"a"] * header["frames"])
                assert result.candidates == with_confidence(header["candidates"], header)
                assert result.fused_frames == header["fused_frames"]
                assert result.confidence == header.get("confidence") and result.accept == header.get("accept", False)
                assert [len(s) for s in result.second_stages] == [r.get("second_stage_bytes", 0)
                                                                  for r in header["returned"]]
            elif message == "query" and entry["request"].get("descriptor"):  # by descriptor: no "reranked" added
                assert client.query_descriptor("campus", [0.0] * 128) == with_confidence(header["candidates"], header)
            else:
                call, expected = CALLS[message]
                assert call(client) == expected(header)
    finally:
        server.close()
