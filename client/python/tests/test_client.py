"""The Python client against a real revisitd over loopback (see conftest.py)."""

import itertools

import pytest

import revisit
import hashlib

from conftest import ACCEPT_AT, Revisitd, calibrated_model, place_image

_names = itertools.count()


def fresh_map(client):
    name = f"m{next(_names)}"
    client.create_map(name)
    return name


def test_upload_and_query_rank_the_revisited_place_first(server):
    with revisit.Client(server) as c:
        hello = c.hello()
        assert hello["protocol"] == 1 and hello["model"]["dim"] == 128 and hello["auth"] == "none"
        m = fresh_map(c)
        for seq in range(12):
            r = c.upload(m, "day", place_image(seq), name=f"p{seq}.png", seq=seq, meta={"x": float(seq)})
            assert r["seq"] == seq and r["duplicate"] is False
        assert c.map_info(m)["places"] == 12
        assert any(x["name"] == m for x in c.list_maps())
        for seq in (0, 5, 11):
            cands = c.query(m, place_image(seq, noise=seq + 1), k=3)
            assert len(cands) == 3
            assert cands[0]["seq"] == seq and cands[0]["name"] == f"p{seq}.png" and cands[0]["meta"]["x"] == seq
            assert set(cands[0]) >= {"name", "traversal", "place_id", "seq", "distance", "score", "meta"}
            assert cands[0]["score"] <= cands[1]["score"] <= cands[2]["score"]
            assert cands[0]["reranked"] is True  # the shipped model has a second stage
            plain = c.query(m, place_image(seq, noise=seq + 1), k=3, rerank=False)
            assert plain[0]["seq"] == seq and all(x["score"] == x["distance"] for x in plain)
            assert plain[0]["reranked"] is False
            assert plain[0]["distance"] <= plain[1]["distance"] <= plain[2]["distance"]
        # By descriptor: the same answer as by image.
        d = c.describe(place_image(5, noise=6))
        assert len(d) == 128
        assert c.query_descriptor(m, d, k=3)[0]["seq"] == 5


def test_pipelined_uploads_report_progress_and_are_retry_safe(server):
    with revisit.Client(server) as c:
        m = fresh_map(c)
        places = [{"traversal": "t", "image": place_image(100 + i), "name": f"{i}.png", "seq": i} for i in range(20)]
        seen = []
        results = c.upload_many(m, places, window=8, progress=lambda done, total, r: seen.append((done, total)))
        assert all(r.ok for r in results) and [r["seq"] for r in results] == list(range(20))
        assert seen[-1] == (20, 20) and len(seen) == 20
        again = c.upload_many(m, places)
        assert all(r["duplicate"] for r in again)
        assert c.map_info(m)["places"] == 20
        # Another image under a taken seq is refused, and that one result carries the error.
        mixed = c.upload_many(m, [{"traversal": "t", "image": place_image(999), "seq": 3}, places[4]])
        assert isinstance(mixed[0]["error"], revisit.PlaceExists) and mixed[1]["duplicate"]
        assert c.delete_places(m, "t", seq=3) == 1
        assert c.map_info(m)["places"] == 19


def test_position_and_time_filters(server):
    with revisit.Client(server) as c:
        m = fresh_map(c)
        c.upload_many(m, [{"traversal": "t", "image": place_image(400 + i), "seq": i, "timestamp": 100.0 * i,
                           "meta": {"x": float(i), "y": 0.0, "lat": 48.0 + 0.001 * i, "lon": 11.0}} for i in range(10)])
        probe = place_image(401, noise=3)
        near = c.query(m, probe, k=10, near=(7, 0, 1.5))
        assert sorted(x["seq"] for x in near) == [6, 7, 8]
        geo = c.query(m, probe, k=10, near={"lat": 48.0, "lon": 11.0, "radius": 120})
        assert sorted(x["seq"] for x in geo) == [0, 1]
        recent = c.query(m, probe, k=10, time_window=(450, None))
        assert sorted(x["seq"] for x in recent) == [5, 6, 7, 8, 9]
        cands, _ = c.query_sequence(m, [probe], k=10, time_window=(None, 150))
        assert sorted(x["seq"] for x in cands) == [0, 1]


def test_kept_images_are_counted_and_a_current_map_needs_no_redescribe(server):
    with revisit.Client(server) as c:
        m = f"k{next(_names)}"
        c.create_map(m, keep_images=True)
        c.upload(m, "t", place_image(7), seq=0)
        info = c.map_info(m)
        assert info["images"]["kept"] and info["images"]["count"] == 1 and info["images"]["bytes"] > 1000
        with pytest.raises(revisit.BadRequest):
            c.redescribe_map(m)  # already described by the running model


def test_each_protocol_error_is_its_own_exception_class(server):
    with revisit.Client(server) as c:
        with pytest.raises(revisit.UnknownMap) as e:
            c.query("no_such_map", place_image(1))
        assert e.value.code == "unknown_map" and isinstance(e.value, revisit.RevisitError)
        m = fresh_map(c)
        with pytest.raises(revisit.MapExists):
            c.create_map(m)
        with pytest.raises(revisit.BadImage):
            c.upload(m, "t", b"not an image")
        with pytest.raises(revisit.BadRequest):
            c.query(m, place_image(1), k=0)
        with pytest.raises(revisit.BadDescriptor):
            c.query_descriptor(m, [0.1] * 64)
        with pytest.raises(revisit.UnknownPlace):
            c.delete_places(m, "nope")
        assert c.stats()["errors"]["unknown_map"] >= 1  # and the connection still works
    with pytest.raises(revisit.ConnectionFailed):
        revisit.Client("127.0.0.1:1")
    assert revisit.error_class("overloaded") is revisit.Overloaded


def test_sequence_window_sends_each_frame_once(server):
    with revisit.Client(server) as c:
        m = fresh_map(c)
        c.upload_many(m, [{"traversal": "ref", "image": place_image(200 + i), "seq": i} for i in range(25)])
        images_before = c.stats()["inference"]["images"]
        w = revisit.SequenceWindow(c, m, frames=4, k=3)
        for i in range(8, 14):
            cands = w.push(place_image(200 + i, noise=i))
        assert c.stats()["inference"]["images"] == images_before + 6
        assert len(w) == 3
        assert cands[0]["seq"] == 13 and cands[0]["frames_matched"] == 4
        assert {"sequence_score", "velocity", "distance"} <= set(cands[0])
        with pytest.raises(revisit.BadImage):
            w.push(b"garbage")
        assert len(w) == 3
        cands, descriptors = c.query_sequence(m, [place_image(210, noise=1), place_image(211, noise=2)], k=1)
        assert cands[0]["seq"] == 11 and len(descriptors) == 2 and len(descriptors[0]) == 128


@pytest.fixture(scope="module")
def calibrated_server(tmp_path_factory):
    """A revisitd running a copy of the shipped model whose sidecar is calibrated (conftest.py)."""
    work = tmp_path_factory.mktemp("calibrated")
    d = Revisitd(work, model=calibrated_model(work / "model"))
    yield d.address
    d.stop()


def test_confidence_of_re_ranked_queries_and_sequence_windows(calibrated_server):
    with revisit.Client(calibrated_server) as c:
        m = fresh_map(c)
        c.upload_many(m, [{"traversal": "ref", "image": place_image(300 + i), "seq": i} for i in range(30)])
        probe = place_image(310, noise=3)
        cands = c.query(m, probe, k=5)
        assert cands[0]["seq"] == 10 and cands[0]["reranked"] is True
        assert 0 <= cands[0]["confidence"] <= 1 and cands[0]["accept"] == (cands[0]["confidence"] >= ACCEPT_AT)
        assert all("confidence" not in x and "accept" not in x for x in cands[1:])  # the answer's, on its best
        # None single-stage, with another shortlist than the calibrated one, or by descriptor.
        assert "confidence" not in c.query(m, probe, k=5, rerank=False)[0]
        assert "confidence" not in c.query(m, probe, k=5, shortlist=20)[0]
        assert "confidence" not in c.query_descriptor(m, c.describe(probe), k=5)[0]

        # A window keeps every frame's second stage: each push is scored over both stages.
        images_before = c.stats()["inference"]["images"]
        frames = [place_image(300 + i, noise=i + 1) for i in range(12, 17)]
        w = revisit.SequenceWindow(c, m, frames=5, k=5)
        for n, frame in enumerate(frames, 1):
            cands = w.push(frame)
            assert w.last.fused_frames == n and len(w.last.frames) == n
            assert all(len(s) == 8 + 7680 for s in w.last.second_stages)
            assert w.last.confidence is not None and 0 <= w.last.confidence <= 1
            assert w.last.accept == (w.last.confidence >= ACCEPT_AT)
            assert cands[0]["confidence"] == w.last.confidence and cands[0]["accept"] == w.last.accept
            assert cands[0]["seq"] == 11 + n
        assert c.stats()["inference"]["images"] == images_before + 5  # one forward pass per frame
        # The same frames as images score the same (the server quantises their second stages as it
        # returns them); sent back as returned, the same again without a forward pass.
        as_images = c.query_sequence(m, frames, k=5)
        assert as_images.fused_frames == 5
        assert [x["place_id"] for x in as_images.candidates] == [x["place_id"] for x in cands]
        for a, b in zip(as_images.candidates, cands):
            assert abs(a["sequence_score"] - b["sequence_score"]) < 1e-4
        again = c.query_sequence(m, w.last.frames, k=5)
        assert again.fused_frames == 5 and abs(again.candidates[0]["sequence_score"] - cands[0]["sequence_score"]) < 1e-4
        assert again.second_stages == w.last.second_stages
        # Plain descriptors: the 128-d alone, and no confidence.
        plain = c.query_sequence(m, w.last.descriptors, k=5)
        assert plain.fused_frames == 0 and plain.confidence is None and "confidence" not in plain.candidates[0]
        assert plain.second_stages == [b""] * 5
        # A second stage that is not the running model's: its tag flipped.
        tampered = list(w.last.frames)
        s = tampered[1].second_stage
        tampered[1] = revisit.DescribedFrame(tampered[1].descriptor, bytes(b ^ 0xFF for b in s[:4]) + s[4:])
        with pytest.raises(revisit.BadDescriptor, match="frame 1"):
            c.query_sequence(m, tampered)
        with pytest.raises(revisit.BadDescriptor):
            w.push(revisit.DescribedFrame(w.last.descriptors[0], b"\x01" * 7688))
        assert len(w) == 4


def test_descriptors_as_numpy_arrays_when_numpy_is_there(server):
    numpy = pytest.importorskip("numpy")
    with revisit.Client(server) as c:
        d = c.describe(place_image(3), as_array=True)
        assert isinstance(d, numpy.ndarray) and d.shape == (128,)


def test_tokens_are_sent_in_hello_and_rights_are_enforced(tmp_path):
    def entry(name, token, role):
        sha = hashlib.sha256(token.encode()).hexdigest()
        return f'[[token]]\nname = "{name}"\nsha256 = "{sha}"\nrole = "{role}"\nmaps = ["*"]\n'

    (tmp_path / "auth.toml").write_text(entry("ops", "admin-secret", "admin") + entry("cam", "read-secret", "read"))
    d = Revisitd(tmp_path, ["--auth-file", str(tmp_path / "auth.toml")])
    try:
        with pytest.raises(revisit.Unauthorized):
            revisit.Client(d.address).list_maps()
        with pytest.raises(revisit.Unauthorized):
            revisit.Client(d.address, token="wrong")
        with revisit.Client(d.address, token="admin-secret") as ops:
            assert ops.hello()["auth"] == "token"
            ops.create_map("campus")
        with revisit.Client(d.address, token="read-secret") as cam:
            assert [m["name"] for m in cam.list_maps()] == ["campus"]
            with pytest.raises(revisit.Forbidden):
                cam.upload("campus", "t", place_image(1))
    finally:
        d.stop()


def test_metrics_and_health_over_http(tmp_path):
    import re
    import time
    import urllib.error
    import urllib.request

    d = Revisitd(tmp_path, ["--http", "127.0.0.1:0"])
    try:
        port = int(re.search(r"monitoring on http://127\.0\.0\.1:(\d+)", d.log_path.read_text()).group(1))
        base = f"http://127.0.0.1:{port}"
        assert urllib.request.urlopen(base + "/healthz").read() == b"ok\n"
        assert urllib.request.urlopen(base + "/readyz").status == 200
        with revisit.Client(d.address) as c:
            c.create_map("campus")
            c.upload("campus", "t", place_image(1), seq=0)
            c.query("campus", place_image(1, noise=1))
            with pytest.raises(revisit.UnknownMap):
                c.query("nope", place_image(1))
        r = urllib.request.urlopen(base + "/metrics")
        assert r.headers["Content-Type"].startswith("text/plain; version=0.0.4")
        text = r.read().decode()
        samples = {}
        for line in text.splitlines():
            if line and not line.startswith("#"):
                name, value = line.rsplit(" ", 1)
                samples[name] = float(value)
        assert samples['revisit_requests_total{type="query"}'] == 2
        assert samples['revisit_errors_total{code="unknown_map"}'] == 1
        assert samples['revisit_request_duration_seconds_count{type="upload"}'] == 1
        assert samples['revisit_request_duration_seconds_bucket{type="query",le="+Inf"}'] == 2
        assert samples['revisit_map_places{map="campus"}'] == 1
        assert samples['revisit_map_index_points{map="campus"}'] == 1
        # The upload and one query: the query on an unknown map is refused before inference.
        assert samples["revisit_inference_images_total"] == 2
        assert samples["revisit_maps"] == 1
        # Build and process figures, as Prometheus' own clients export them.
        assert any(re.fullmatch(r'revisit_build_info\{version="\d+\.\d+\.\d+"\}', n) and v == 1
                   for n, v in samples.items()), text
        for name in ("process_resident_memory_bytes", "process_virtual_memory_bytes", "process_cpu_seconds_total",
                     "process_open_fds", "process_max_fds", "process_start_time_seconds"):
            assert samples[name] > 0, name
        assert time.time() - 600 < samples["process_start_time_seconds"] <= time.time() + 1
        # Every family is declared before its samples.
        for name in samples:
            family = re.sub(r"(_bucket|_sum|_count)?(\{.*)?$", "", name)
            assert f"# TYPE {family} " in text or f"# TYPE {re.sub(r'{.*', '', name)} " in text, name
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(base + "/nope")
        assert e.value.code == 404
    finally:
        d.stop()
