"""The client against a buggy, overloaded or hostile server (tests/hostile.py): frame-size cap,
linear reads, strict reply validation, and the per-call deadline. No revisitd needed."""

import json
import threading
import time
import tracemalloc

import pytest

import revisit
from revisit.client import DESCRIBE, HELLO, QUERY, UPLOAD

from hostile import ERROR, RESPONSE, HostileServer

GIB = 1 << 30
MIB = 1 << 20


@pytest.fixture
def serve():
    """serve(script) -> a HostileServer running script(peer) for each connection."""
    servers = []

    def start(script):
        servers.append(HostileServer(script))
        return servers[-1]

    yield start
    for s in servers:
        s.close()


def answer_each(make_reply):
    """A script that answers every request with make_reply(request) -> (header, body[, type])."""

    def script(peer):
        while True:
            request = peer.read_request()
            header, body, *msg_type = make_reply(request)
            peer.send_frame(msg_type[0] if msg_type else request.type | RESPONSE, request.id, header, body)

    return script


# ---- 1. frame-size cap ----------------------------------------------------------------------


@pytest.mark.parametrize("header_len, body_len", [(2, 4 * GIB - 1), (4 * GIB - 1, 0), (40 * MIB, 40 * MIB)])
def test_an_oversized_announced_frame_raises_protocol_error_without_allocating(serve, header_len, body_len):
    closed = threading.Event()

    def script(peer):
        request = peer.read_request()
        try:
            peer.send_frame(request.type | RESPONSE, request.id, b"{}", header_len=header_len, body_len=body_len)
            if peer.wait_closed():
                closed.set()
        except ConnectionError:  # reset by the client while sending
            closed.set()

    server = serve(script)
    client = revisit.Client(server.address, timeout=30)
    tracemalloc.start()
    t0 = time.monotonic()
    try:
        with pytest.raises(revisit.ProtocolError) as e:
            client.describe(b"image")
        elapsed = time.monotonic() - t0
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert e.value.code == "protocol_error" and isinstance(e.value, revisit.RevisitError)
    message = str(e.value)
    assert f"{header_len} header" in message and f"{body_len} body" in message
    assert str(revisit.DEFAULT_MAX_REPLY_BYTES) in message
    assert peak < MIB, f"{peak} bytes allocated for a refused frame"
    assert elapsed < 10, "the client waited for the body instead of refusing the announced length"
    assert closed.wait(5), "the client did not close the connection"
    with pytest.raises(revisit.ConnectionLost):
        client.stats()


HELLO_REPLY = {"server": "revisitd", "server_version": "x", "protocol": 1, "auth": "none",
               "max_frame_bytes": 1 << 40,
               "model": {"identity": "m", "architecture": "a", "dim": 128, "input_width": 160, "input_height": 120}}


def test_the_cap_is_the_clients_whatever_the_hello_announces(serve):
    def script(peer):
        peer.reply(peer.read_request(), HELLO_REPLY)
        request = peer.read_request()
        peer.send_frame(request.type | RESPONSE, request.id, b"{}", b"", body_len=100 * MIB)
        peer.wait_closed()

    client = revisit.Client(serve(script).address, timeout=30)
    assert client.hello()["max_frame_bytes"] == 1 << 40
    with pytest.raises(revisit.ProtocolError, match="104857600 body"):
        client.describe(b"image")


def test_max_reply_bytes_is_settable(serve):
    server = serve(answer_each(lambda r: ({"dim": 512}, bytes(2048))))
    assert len(revisit.Client(server.address).describe(b"image")) == 512
    small = revisit.Client(server.address, max_reply_bytes=1024)
    with pytest.raises(revisit.ProtocolError, match="limit of 1024"):
        small.describe(b"image")


# ---- 2. linear reads ------------------------------------------------------------------------


class SmallReads:
    """A socket whose reads return at most 64 KiB, as from a real network (loopback hands over
    megabytes at once, which would hide a quadratic buffer)."""

    def __init__(self, sock):
        self._sock = sock

    def recv(self, n, *flags):
        return self._sock.recv(min(n, 64 << 10), *flags)

    def recv_into(self, buffer, nbytes=0, *flags):
        return self._sock.recv_into(memoryview(buffer)[:min(nbytes or len(buffer), 64 << 10)], 0, *flags)

    def __getattr__(self, name):
        return getattr(self._sock, name)


def test_large_bodies_are_read_in_linear_time(serve):
    payload = memoryview(bytes(64 * MIB))
    server = serve(answer_each(lambda r: ({"dim": r.header["size"] // 4}, payload[:r.header["size"]])))
    client = revisit.Client(server.address, timeout=30, max_reply_bytes=80 * MIB)
    client._sock = SmallReads(client._sock)

    def best_time(size):
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            _, body = client.call(DESCRIBE, {"size": size})
            times.append(time.perf_counter() - t0)
            assert len(body) == size
        return min(times)

    small, large = best_time(8 * MIB), best_time(64 * MIB)
    # 8 times the bytes: 8 to 15 times the time when linear (caches), 64 times when quadratic
    # (the old `buffer += chunk` took over 10 s for 64 MiB in 64 KiB reads).
    assert large / small < 32, f"8 MiB in {small:.3f} s, 64 MiB in {large:.3f} s"
    client.close()


# ---- 3. malformed replies -------------------------------------------------------------------

PLACE = {"place_id": 7, "traversal": "day", "seq": 3, "name": "a.png", "meta": {"x": 1.0}}
CANDIDATE = {**PLACE, "distance": 0.5, "score": -1.5}
SEQUENCE_CANDIDATE = {**PLACE, "distance": 0.5, "sequence_score": -1.0, "velocity": 1.0, "frames_matched": 2}
MAP_INFO = {"name": "m", "places": 1, "created_at": 1.5e9,
            "traversals": [{"name": "day", "places": 1, "first_seq": 0, "last_seq": 0}],
            "model": {"identity": "m", "dim": 128, "compatible": True},
            "index": {"type": "flann_kdtree_forest", "trees": 4, "checks": 64, "points": 1, "state": "loaded",
                      "unsaved_changes": False}}
STATS = {"requests": {"query": 1}, "errors": {}, "uptime_s": 2.5, "connections": {"open": 1, "total": 2},
         "inflight": 0, "buffered_request_bytes": 0, "queued_reply_bytes": 0,
         "inference": {"images": 1, "batches": 1, "mean_batch": 1.0, "queued": 0, "rejected_overloaded": 0,
                       "failures": 0, "workers": 2, "engine": "xnnpack", "max_batch": 8},
         "maps": 1, "model": "m"}


def changed(obj, **fields):
    return {**obj, **fields}


def without(obj, key):
    return {k: v for k, v in obj.items() if k != key}


def query(c):
    return c.query("m", b"image")


def sequence(*frames):
    return lambda c: c.query_sequence("m", list(frames) or [b"image"])


QUERY_REPLY = {"map": "m", "reranked": True, "candidates": [CANDIDATE]}
SEQUENCE = {"map": "m", "frames": 1, "dim": 4, "velocity": [0.5, 2.0], "candidates": [SEQUENCE_CANDIDATE]}


# (id, the call, reply header, reply body, reply type or None, what the message names: the field's
# path in proto/reply_json.cc's words, as the C++ client names it)
MALFORMED = [
    ("not json", query, b"{not json", b"", None, "not UTF-8 JSON"),
    ("deep nesting", query, b"[" * 100000 + b"]" * 100000, b"", None, "nested too deeply"),
    ("deep nesting in a field", query, b'{"candidates": ' + b"[" * 50000 + b"]" * 50000 + b"}", b"", None,
     "nested too deeply"),
    ("header is []", query, b"[]", b"", None, "an array, not a JSON object"),
    ("header is a string", query, b'"candidates"', b"", None, "a string, not a JSON object"),
    ("not utf-8", query, b'{"map": "\xff\xfe"}', b"", None, "not UTF-8 JSON"),
    ("NaN", query, b'{"candidates": [], "reranked": NaN}', b"", None, "NaN"),
    ("map missing", query, without(QUERY_REPLY, "map"), b"", None, "query reply from the server: 'map' is missing"),
    ("place_id is a string", query, changed(QUERY_REPLY, candidates=[changed(CANDIDATE, place_id="seven")]),
     b"", None, "'candidates[0].place_id' is not an integer"),
    ("candidates is a number", query, changed(QUERY_REPLY, candidates=5), b"", None, "'candidates' is not an array"),
    ("candidates missing", query, without(QUERY_REPLY, "candidates"), b"", None, "'candidates' is missing"),
    ("a candidate is a number", query, changed(QUERY_REPLY, candidates=[CANDIDATE, 3]), b"", None,
     "'candidates[1]' is not an object"),
    ("distance missing", query, changed(QUERY_REPLY, candidates=[CANDIDATE, without(CANDIDATE, "distance")]), b"",
     None, "'candidates[1].distance' is missing"),
    ("seq is a bool", query, changed(QUERY_REPLY, candidates=[changed(CANDIDATE, seq=True)]), b"", None,
     "'candidates[0].seq' is not an integer"),
    ("seq is past int64", query, changed(QUERY_REPLY, candidates=[changed(CANDIDATE, seq=1 << 63)]), b"", None,
     "'candidates[0].seq' is out of range"),
    ("meta is an array", query, changed(QUERY_REPLY, candidates=[changed(CANDIDATE, meta=[])]), b"", None,
     "'candidates[0].meta' is not an object"),
    ("distance overflows", query, json.dumps(changed(QUERY_REPLY, candidates=[changed(CANDIDATE, distance=0.25)]))
     .replace("0.25", "1e999").encode(), b"", None, "'candidates[0].distance' is out of range"),
    ("distance past a float", query, changed(QUERY_REPLY, candidates=[changed(CANDIDATE, distance=1e300)]), b"",
     None, "'candidates[0].distance' is out of range"),
    ("timestamp is a string", query, changed(QUERY_REPLY, candidates=[CANDIDATE, changed(CANDIDATE, timestamp="noon")]),
     b"", None, "'candidates[1].timestamp' is not a number"),
    ("reranked is a string", query, changed(QUERY_REPLY, reranked="yes"), b"", None, "'reranked' is not a boolean"),
    ("error without a code", query, {"message": "boom"}, b"", ERROR, "error reply from the server: 'code' is missing"),
    ("error code is a number", query, {"code": 5, "message": "boom"}, b"", ERROR, "'code' is not a string"),
    ("error code is empty", query, {"code": "", "message": "boom"}, b"", ERROR, "'code' is empty"),
    ("error without a message", query, {"code": "internal"}, b"", ERROR, "'message' is missing"),
    ("error message is a number", query, {"code": "internal", "message": 3}, b"", ERROR, "'message' is not a string"),
    ("answer of another type", query, {"dim": 128}, bytes(512), DESCRIBE | RESPONSE, "message type 0x88"),
    ("create_map without map", lambda c: c.create_map("m"), {"created": True}, b"", None, "'map' is missing"),
    ("upload without duplicate", lambda c: c.upload("m", "day", b"image", seq=3), PLACE, b"", None,
     "'duplicate' is missing"),
    ("list_maps name is a number", lambda c: c.list_maps(),
     {"maps": [{"name": 1, "places": 1, "traversals": 1, "model_compatible": True}]}, b"", None,
     "'maps[0].name' is not a string"),
    ("map_info last_seq is null", lambda c: c.map_info("m"),
     changed(MAP_INFO, traversals=[{"name": "day", "places": 1, "first_seq": 0, "last_seq": None}]), b"", None,
     "'traversals[0].last_seq' is missing"),
    ("map_info index.state missing", lambda c: c.map_info("m"),
     changed(MAP_INFO, index=without(MAP_INFO["index"], "state")), b"", None, "'index.state' is missing"),
    ("map_info redescribe.done missing", lambda c: c.map_info("m"),
     changed(MAP_INFO, redescribe={"state": "running", "total": 3}), b"", None, "'redescribe.done' is missing"),
    ("map_info index.trees past int32", lambda c: c.map_info("m"),
     changed(MAP_INFO, index=changed(MAP_INFO["index"], trees=1 << 40)), b"", None, "'index.trees' is out of range"),
    ("stats counter is a string", lambda c: c.stats(), changed(STATS, requests={"query": "x"}), b"", None,
     "'requests.query' is not an integer >= 0"),
    ("stats counter is negative", lambda c: c.stats(), changed(STATS, errors={"internal": -1}), b"", None,
     "'errors.internal' is not an integer >= 0"),
    ("stats uptime is a string", lambda c: c.stats(), changed(STATS, uptime_s="1"), b"", None,
     "'uptime_s' is not a number"),
    ("hello model.dim is a string", lambda c: c.hello(),
     changed(HELLO_REPLY, model=changed(HELLO_REPLY["model"], dim="128")), b"", None, "'model.dim' is not an integer"),
    ("hello protocol is a float", lambda c: c.hello(), changed(HELLO_REPLY, protocol=1e12), b"", None,
     "'protocol' is not an integer"),
    ("deleted is a string", lambda c: c.delete_places("m", "day"), {"map": "m", "traversal": "day", "deleted": "4"},
     b"", None, "'deleted' is not an integer"),
    ("total is a float", lambda c: c.redescribe_map("m"), {"map": "m", "started": True, "total": 2.0}, b"", None,
     "'total' is not an integer"),
    ("describe body of another length", lambda c: c.describe(b"image"), {"dim": 128}, bytes(10), None,
     "'dim' is 128, but the body holds 10 bytes"),
    ("describe dim missing", lambda c: c.describe(b"image"), {}, bytes(512), None, "'dim' is missing"),
    ("describe dim 0", lambda c: c.describe(b"image"), {"dim": 0}, b"", None,
     "'dim' is not a positive number of floats"),
    ("frames_matched is a float", sequence(), changed(SEQUENCE, candidates=[changed(SEQUENCE_CANDIDATE,
     frames_matched=1.5)]), bytes(16), None, "'candidates[0].frames_matched' is not an integer"),
    ("velocity missing", sequence(), without(SEQUENCE, "velocity"), bytes(16), None, "'velocity' is missing"),
    ("velocity of one number", sequence(), changed(SEQUENCE, velocity=[1.0]), bytes(16), None,
     "'velocity' does not hold 2 numbers"),
    ("sequence frames 0", sequence(), changed(SEQUENCE, frames=0), bytes(16), None, "'frames' is not 1 or more"),
    ("sequence frames not the frames sent", sequence(b"a", b"b"), SEQUENCE, bytes(32), None,
     "'frames' is 1, not the 2 sent"),
    ("query_sequence body too short", sequence(b"a", b"b"), changed(SEQUENCE, frames=2), bytes(16), None,
     "not 2 x 4 x dim"),
    ("confidence above 1", query, changed(QUERY_REPLY, confidence=1.5, accept=True), b"", None,
     "'confidence' is not a probability (0..1)"),
    ("confidence is a string", query, changed(QUERY_REPLY, confidence="high", accept=True), b"", None,
     "'confidence' is not a number"),
    ("confidence is null", query, changed(QUERY_REPLY, confidence=None, accept=True), b"", None,
     "'confidence' is missing"),
    ("accept without confidence", query, changed(QUERY_REPLY, accept=True), b"", None, "'confidence' is missing"),
    ("confidence without accept", query, changed(QUERY_REPLY, confidence=0.5), b"", None, "'accept' is missing"),
    ("accept is a number", query, changed(QUERY_REPLY, confidence=0.5, accept=1), b"", None,
     "'accept' is not a boolean"),
    ("sequence confidence is negative", sequence(), changed(SEQUENCE, confidence=-0.5, accept=False), bytes(16),
     None, "'confidence' is not a probability (0..1)"),
    ("fused_frames above the frames sent", sequence(), changed(SEQUENCE, fused_frames=2), bytes(16), None,
     "'fused_frames' is not 0 .. 1 (the frames sent)"),
    ("fused_frames is a float", sequence(), changed(SEQUENCE, fused_frames=1.0), bytes(16), None,
     "'fused_frames' is not an integer"),
    ("returned lists another number of frames", sequence(b"a", b"b"),
     changed(SEQUENCE, frames=2, candidates=[], returned=[{"type": "descriptor", "bytes": 16}]), bytes(32), None,
     "'returned' lists 1 frames, not the 2 of 'frames'"),
    ("returned is an object", sequence(b"a"),
     changed(SEQUENCE, candidates=[], returned={"type": "descriptor", "bytes": 16}), bytes(16), None,
     "'returned' is not an array"),
    ("returned frame of an unknown type", sequence(b"a"),
     changed(SEQUENCE, candidates=[], returned=[{"type": "image", "bytes": 16}]), bytes(16), None,
     "'returned[0].type' is \"image\", not \"descriptor\" or \"described\""),
    ("returned descriptor of another size", sequence(b"a"),
     changed(SEQUENCE, candidates=[], returned=[{"type": "descriptor", "bytes": 12}]), bytes(12), None,
     "'returned[0].bytes' is 12, not 4 x dim (16)"),
    ("described frame without second_stage_bytes", sequence(b"a"),
     changed(SEQUENCE, candidates=[], returned=[{"type": "described", "bytes": 20}]), bytes(20), None,
     "'returned[0].second_stage_bytes' is missing"),
    ("described frame with second_stage_bytes 0", sequence(b"a"),
     changed(SEQUENCE, candidates=[], returned=[{"type": "described", "bytes": 16, "second_stage_bytes": 0}]),
     bytes(16), None, "'returned[0].second_stage_bytes' is not 1 or more"),
    ("described frame whose bytes disagree", sequence(b"a"),
     changed(SEQUENCE, candidates=[], returned=[{"type": "described", "bytes": 20, "second_stage_bytes": 3}]),
     bytes(20), None, "'returned[0].bytes' is 20, not 4 x dim (16) + second_stage_bytes"),
    ("returned frames past the body", sequence(b"a"),
     changed(SEQUENCE, candidates=[], returned=[{"type": "described", "bytes": 20, "second_stage_bytes": 4}]),
     bytes(18), None, "'returned' runs past the body of 18 bytes at frame 0"),
    ("body longer than the returned frames", sequence(b"a"),
     changed(SEQUENCE, candidates=[], returned=[{"type": "descriptor", "bytes": 16}]), bytes(20), None,
     "'returned' adds up to 16 bytes, the body has 20"),
]


@pytest.mark.parametrize("do, header, body, msg_type, names", [m[1:] for m in MALFORMED],
                         ids=[m[0] for m in MALFORMED])
def test_a_malformed_reply_raises_protocol_error_naming_the_field(serve, do, header, body, msg_type, names):
    server = serve(answer_each(lambda r: (header, body, msg_type or r.type | RESPONSE)))
    with revisit.Client(server.address, timeout=10) as client:
        with pytest.raises(revisit.ProtocolError) as e:
            do(client)
    assert e.value.code == "protocol_error" and isinstance(e.value, revisit.RevisitError)
    assert names in str(e.value)


def test_after_a_malformed_reply_the_connection_is_still_usable(serve):
    deleted = {"map": "m", "traversal": "t", "deleted": 1}
    replies = iter([b"{not json", json.dumps(changed(deleted, deleted="one")).encode(), json.dumps(deleted).encode()])
    server = serve(answer_each(lambda r: (next(replies), b"")))
    with revisit.Client(server.address, timeout=10) as client:
        with pytest.raises(revisit.ProtocolError, match="not UTF-8 JSON"):
            client.delete_places("m", "t")
        with pytest.raises(revisit.ProtocolError, match="'deleted' is not an integer"):
            client.delete_places("m", "t")
        assert client.delete_places("m", "t") == 1


def test_in_a_batch_a_malformed_answer_fails_that_item_alone(serve):
    def reply(request):  # the image "bad" gets a malformed answer, the others good ones
        bad = request.body == b"bad"
        if request.type == UPLOAD:
            return changed(PLACE, duplicate="no" if bad else False), b""
        return changed(QUERY_REPLY, reranked=False, candidates=[changed(CANDIDATE, score="x") if bad else CANDIDATE]), b""

    server = serve(answer_each(reply))
    with revisit.Client(server.address, timeout=10) as client:
        good, bad, again = client.query_many("m", [b"good", b"bad", b"good"])
        uploads = client.upload_many("m", [{"traversal": "t", "image": image} for image in (b"bad", b"good")])
    assert good == again == [changed(CANDIDATE, reranked=False)]
    assert isinstance(bad, revisit.ProtocolError) and "'candidates[0].score' is not a number" in str(bad)
    assert isinstance(uploads[0]["error"], revisit.ProtocolError) and "'duplicate' is not a boolean" in str(
        uploads[0]["error"])
    assert uploads[1].ok and uploads[1]["duplicate"] is False


def test_well_formed_replies_are_returned_as_sent(serve):
    replies = {QUERY: changed(QUERY_REPLY, candidates=[CANDIDATE, changed(CANDIDATE, timestamp=5)]),
               HELLO: HELLO_REPLY}
    server = serve(answer_each(lambda r: (replies[r.type], b"")))
    with revisit.Client(server.address, timeout=10) as client:
        assert client.hello() == HELLO_REPLY
        candidates = client.query("m", b"image")
    assert candidates == [changed(CANDIDATE, reranked=True), changed(CANDIDATE, timestamp=5, reranked=True)]


def test_confidence_goes_onto_the_first_candidate(serve):
    reply = changed(QUERY_REPLY, candidates=[CANDIDATE, changed(CANDIDATE, place_id=8)], confidence=0.96, accept=True)
    server = serve(answer_each(lambda r: (reply, b"")))
    with revisit.Client(server.address, timeout=10) as client:
        first, second = client.query("m", b"image")
        [batch] = client.query_many("m", [b"image"])
    assert first == changed(CANDIDATE, reranked=True, confidence=0.96, accept=True)
    assert "confidence" not in second and "accept" not in second
    assert batch[0]["confidence"] == 0.96 and batch[0]["accept"] is True


def test_sequences_send_frames_back_as_returned_with_their_second_stages(serve):
    """Push k's frame comes back as descriptor [k] * 4 with a second stage of 8 x chr(a + k); a
    window sends each earlier frame back exactly so, as a described frame."""
    requests = []

    def reply(request):
        requests.append(request)
        k = len(requests) - 1
        n = len(request.header["frames"])
        returned = [{"type": "described", "bytes": 24, "second_stage_bytes": 8}] * n
        body = (revisit.encode_descriptor([float(k)] * 4) + bytes([97 + k]) * 8) * n
        return changed(SEQUENCE, frames=n, fused_frames=n, confidence=0.25, accept=False,
                       candidates=[SEQUENCE_CANDIDATE, changed(SEQUENCE_CANDIDATE, place_id=8)],
                       returned=returned), body

    server = serve(answer_each(reply))
    with revisit.Client(server.address, timeout=10) as client:
        result = client.query_sequence("m", [b"img", revisit.DescribedFrame([0.5] * 4, b"xyz"), [0.25] * 4])
        sent = requests[-1]
        assert sent.header["second_stage"] is True
        assert sent.header["frames"] == [{"type": "image", "bytes": 3},
                                         {"type": "described", "second_stage_bytes": 3, "bytes": 19},
                                         {"type": "descriptor", "bytes": 16}]
        assert sent.body == (b"img" + revisit.encode_descriptor([0.5] * 4) + b"xyz" +
                             revisit.encode_descriptor([0.25] * 4))
        candidates, descriptors = result  # unpacks as it always did
        assert descriptors == [[0.0] * 4] * 3 and result.descriptors == descriptors
        assert result.second_stages == [b"a" * 8] * 3
        assert result.frames[0] == revisit.DescribedFrame([0.0] * 4, b"a" * 8)
        assert result.confidence == 0.25 and result.accept is False and result.fused_frames == 3
        assert candidates[0]["confidence"] == 0.25 and candidates[0]["accept"] is False
        assert "confidence" not in candidates[1]

        window = revisit.SequenceWindow(client, "m", frames=3)
        for image in (b"i0", b"i1", b"i2", b"i3"):
            window.push(image)
        assert len(window) == 2 and window.last.fused_frames == 3 and window.last.confidence == 0.25
        fourth = requests[-1]
        assert fourth.header["frames"] == [{"type": "described", "second_stage_bytes": 8, "bytes": 24}] * 2 + [
            {"type": "image", "bytes": 2}]
        assert fourth.body == (revisit.encode_descriptor([2.0] * 4) + b"c" * 8 +
                               revisit.encode_descriptor([3.0] * 4) + b"d" * 8 + b"i3")
        window.push([9.0] * 4)  # a plain descriptor: sent as one
        assert requests[-1].header["frames"][-1] == {"type": "descriptor", "bytes": 16}
    # A server older than described frames: descriptors only, no second stages, no confidence.
    old = serve(answer_each(lambda r: (changed(SEQUENCE, frames=2), bytes(32))))
    with revisit.Client(old.address, timeout=10) as client:
        result = client.query_sequence("m", [b"a", b"b"])
    assert result.second_stages == [b"", b""] and result.fused_frames == 0
    assert result.confidence is None and result.accept is False and "confidence" not in result.candidates[0]


def test_error_codes_map_to_their_classes(serve):
    codes = iter(["unavailable", "a_code_from_a_newer_server"])
    server = serve(answer_each(lambda r: ({"code": next(codes), "message": "db down"}, b"", ERROR)))
    with revisit.Client(server.address, timeout=10) as client:
        with pytest.raises(revisit.Unavailable, match="db down"):
            client.stats()
        with pytest.raises(revisit.RevisitError) as e:
            client.stats()
    assert e.value.code == "a_code_from_a_newer_server"


# ---- 4. the call's deadline -----------------------------------------------------------------


def never_answers(peer):
    peer.read_request()
    peer.wait_closed()


def trickles_a_header(peer):
    """A frame announcing a 10,000-byte header, then one byte of it every 50 ms."""
    request = peer.read_request()
    peer.send_frame(request.type | RESPONSE, request.id, b"", header_len=10000)
    while peer.pause(0.05):
        peer.conn.sendall(b" ")


def answers_other_ids(peer):
    """Well-formed answers and errors every 50 ms, to every request id but the one asked."""
    request = peer.read_request()
    other = request.id + 1
    while peer.pause(0.05):
        peer.send_frame(request.type | RESPONSE, other, changed(QUERY_REPLY, candidates=[]))
        peer.send_frame(ERROR, other + 1, {"code": "internal", "message": "not yours"})
        other += 2


def answers_all_but_the_last(peer):
    """Answers the first two of a pipelined query_many, never the third; then trickles stale frames."""
    requests = [peer.read_request() for _ in range(3)]
    for r in requests[:2]:
        peer.reply(r, changed(QUERY_REPLY, candidates=[]))
    while peer.pause(0.05):
        peer.reply(requests[0], changed(QUERY_REPLY, candidates=[]))


DEADLINE_CASES = [
    (never_answers, query),
    (trickles_a_header, query),
    (answers_other_ids, query),
    (answers_all_but_the_last, lambda c: c.query_many("m", [b"a", b"b", b"c"])),
]


@pytest.mark.parametrize("script, do", DEADLINE_CASES, ids=[c[0].__name__ for c in DEADLINE_CASES])
def test_a_call_ends_at_its_deadline_whatever_the_server_sends(serve, script, do):
    client = revisit.Client(serve(script).address, timeout=1)
    t0 = time.monotonic()
    with pytest.raises(revisit.Timeout) as e:
        do(client)
    elapsed = time.monotonic() - t0
    assert e.value.code == "timeout" and isinstance(e.value, revisit.RevisitError)
    assert "timeout of 1 s" in str(e.value)
    assert 0.9 <= elapsed < 4, f"the call took {elapsed:.2f} s against a deadline of 1 s"
    with pytest.raises(revisit.ConnectionLost, match="closed"):  # the half-read stream is not reused
        client.stats()


def silent(peer):
    peer.wait_closed()


@pytest.mark.parametrize("options", [{"tls": True}, {"token": "secret"}], ids=["tls handshake", "token hello"])
def test_connecting_ends_at_the_deadline(serve, options):
    t0 = time.monotonic()
    with pytest.raises(revisit.Timeout, match="connecting to"):
        revisit.Client(serve(silent).address, timeout=1, **options)
    assert time.monotonic() - t0 < 4


def test_the_timeout_is_checked_and_defaults_to_60_s(serve):
    address = serve(silent).address
    assert revisit.DEFAULT_TIMEOUT == 60
    assert revisit.Client(address).timeout == 60
    for bad in (0, -1, None, True, float("inf"), float("nan"), "5"):
        with pytest.raises(ValueError):
            revisit.Client(address, timeout=bad)


def test_fields_a_newer_server_adds_are_left_out_and_an_older_servers_take_their_defaults(serve):
    """As proto/reply_json.cc's FromJson: what the client returns is the protocol's field list."""
    newer = changed(QUERY_REPLY, added_later={"anything": 1},
                    candidates=[changed(CANDIDATE, added_later=2)])
    older_info = without(without(MAP_INFO, "images"), "rerank")
    older_query = {"map": "m", "candidates": [without(without(CANDIDATE, "score"), "meta")]}
    replies = iter([newer, older_info, older_query])
    server = serve(answer_each(lambda r: (next(replies), b"")))
    with revisit.Client(server.address, timeout=10) as client:
        assert client.query("m", b"image") == [changed(CANDIDATE, reranked=True)]
        info = client.map_info("m")
        older = client.query("m", b"image")
    assert info["images"] == {"kept": False, "count": 0, "bytes": 0}
    assert info["rerank"] == {"places": 0, "dim": 0, "bytes_per_place": 0} and "redescribe" not in info
    assert older == [changed(CANDIDATE, score=CANDIDATE["distance"], meta={}, reranked=False)]


def test_negative_integers_read_where_the_cpp_reader_reads_them(serve):
    """index.checks is -1 for exact search (this client used to refuse it); seq is any int64."""
    exact = changed(MAP_INFO, index=changed(MAP_INFO["index"], checks=-1))
    replies = iter([exact, changed(QUERY_REPLY, candidates=[changed(CANDIDATE, seq=-3)])])
    server = serve(answer_each(lambda r: (next(replies), b"")))
    with revisit.Client(server.address, timeout=10) as client:
        assert client.map_info("m")["index"]["checks"] == -1
        assert client.query("m", b"image")[0]["seq"] == -3
