"""Typed replies: every successful answer's JSON header, one class per message, with the fields
of proto/replies.h under the same names (PROTOCOL.md documents each).

`Reply.from_json(header)` reads a header as proto/reply_json.cc's FromJson does: a field the
reply needs that is missing or null, of another JSON type, out of its C++ type's range or not
fitting the rest of the reply raises revisit.ProtocolError naming the field by its path, in the
C++ reader's words ("'index.state' is missing", "'candidates[2].seq' is not an integer"); fields
it does not know are ignored; fields older servers did not send take the defaults below.
`reply.to_json()` writes the header as the server (ToJson) sends it, with the protocol's names.

One difference from the C++ reader: JSON has no infinities, but Python's json reads a literal
too large for a double (1e999) as one; a number field holding it is 'out of range' here.
"""

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Type, TypeVar

_INT64_MIN, _INT64_MAX, _UINT64_END = -(1 << 63), (1 << 63) - 1, 1 << 64
_INT32_MIN, _INT32_MAX = -(1 << 31), (1 << 31) - 1
_FLOAT_MAX = 3.4028234663852886e38  # the largest finite float32


class _Bad(Exception):
    """Raised inside this module only; from_json turns it into revisit.ProtocolError."""


def _protocol_error(message: str) -> Exception:
    from .client import error_class  # client.py imports this module

    return error_class("protocol_error")(message, "protocol_error")


def _is_number(v: Any) -> bool:
    return type(v) in (int, float)


class _Reader:
    """One JSON object of a reply, read field by field (as reply_json.cc's Reader): each accessor
    raises _Bad naming the field by its path when it is missing (or null) or of another type."""

    def __init__(self, j: Any, path: str = ""):
        if type(j) is not dict:
            raise _Bad(("'" + path + "'" if path else "the reply") + " is not an object")
        self.j, self.path = j, path

    def has(self, key: str) -> bool:
        return self.j.get(key) is not None

    def name(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def fail(self, key: str, why: str):
        raise _Bad(f"'{self.name(key)}' {why}")

    def _at(self, key: str) -> Any:
        v = self.j.get(key)
        if v is None:
            self.fail(key, "is missing")
        return v

    def _array(self, key: str) -> list:
        v = self._at(key)
        if type(v) is not list:
            self.fail(key, "is not an array")
        return v

    def string(self, key: str) -> str:
        v = self._at(key)
        if type(v) is not str:
            self.fail(key, "is not a string")
        return v

    def boolean(self, key: str) -> bool:
        v = self._at(key)
        if type(v) is not bool:
            self.fail(key, "is not a boolean")
        return v

    def number(self, key: str) -> float:
        return _number_of(self._at(key), self.name(key))

    def float32(self, key: str) -> float:
        """A finite number that a float32 holds (distances, scores)."""
        v = self.number(key)
        if abs(v) > _FLOAT_MAX:
            self.fail(key, "is out of range")
        return v

    def probability(self, key: str) -> float:
        v = self.number(key)
        if not 0 <= v <= 1:
            self.fail(key, "is not a probability (0..1)")
        return v

    def integer(self, key: str) -> int:
        return _int_of(self._at(key), self.name(key))

    def small_int(self, key: str) -> int:
        v = self.integer(key)
        if not _INT32_MIN <= v <= _INT32_MAX:
            self.fail(key, "is out of range")
        return v

    def object_value(self, key: str) -> Dict[str, Any]:
        """Any JSON object (a place's meta)."""
        v = self._at(key)
        if type(v) is not dict:
            self.fail(key, "is not an object")
        return v

    def obj(self, key: str) -> "_Reader":
        return _Reader(self._at(key), self.name(key))

    def objects(self, key: str) -> List["_Reader"]:
        return [_Reader(v, f"{self.name(key)}[{i}]") for i, v in enumerate(self._array(key))]

    def numbers(self, key: str, n: int) -> List[float]:
        v = self._array(key)
        if len(v) != n:
            self.fail(key, f"does not hold {n} numbers")
        return [_number_of(x, f"{self.name(key)}[{i}]") for i, x in enumerate(v)]

    def counters(self, key: str) -> Dict[str, int]:
        """An object of counters: name -> integer >= 0."""
        v = self.object_value(key)
        for name, n in v.items():
            if type(n) is not int or not 0 <= n < _UINT64_END:
                raise _Bad(f"'{self.name(key)}.{name}' is not an integer >= 0")
        return dict(v)


def _number_of(v: Any, name: str) -> float:
    if not _is_number(v):
        raise _Bad(f"'{name}' is not a number")
    try:
        x = float(v)
    except OverflowError:  # an integer past a double
        raise _Bad(f"'{name}' is out of range") from None
    if not math.isfinite(x):
        raise _Bad(f"'{name}' is out of range")
    return x


def _int_of(v: Any, name: str) -> int:
    # As nlohmann reads JSON: integers below int64 or past uint64 are floating-point numbers.
    if type(v) is not int or not _INT64_MIN <= v < _UINT64_END:
        raise _Bad(f"'{name}' is not an integer")
    if v > _INT64_MAX:
        raise _Bad(f"'{name}' is out of range")
    return v


R = TypeVar("R")


def _parse(cls: Type[R], header: Any, read: Callable[[_Reader], R]) -> R:
    try:
        return read(_Reader(header))
    except _Bad as bad:
        raise _protocol_error(f"malformed {cls.MESSAGE} reply from the server: {bad}") from None


# ---- hello ----


@dataclass
class ModelInfo:
    """The model a server runs."""
    identity: str = ""  # hex SHA-256 of the model file and its preprocessing/output fields
    architecture: str = ""  # its sidecar's architecture name
    dim: int = 0  # floats per descriptor
    input_width: int = 0  # pixels of the image the model reads
    input_height: int = 0


@dataclass
class HelloReply:
    MESSAGE = "hello"
    server: str = ""  # "revisitd"
    server_version: str = ""  # its release
    protocol: int = 0  # wire protocol it speaks
    auth: str = ""  # "none" (no auth file) or "token"
    max_frame_bytes: int = 0  # largest request frame it takes, bytes (header and body)
    model: ModelInfo = field(default_factory=ModelInfo)

    @classmethod
    def from_json(cls, header: Any) -> "HelloReply":
        def read(r):
            m = r.obj("model")
            return cls(r.string("server"), r.string("server_version"), r.small_int("protocol"), r.string("auth"),
                       r.integer("max_frame_bytes"),
                       ModelInfo(m.string("identity"), m.string("architecture"), m.small_int("dim"),
                                 m.small_int("input_width"), m.small_int("input_height")))
        return _parse(cls, header, read)

    def to_json(self) -> Dict[str, Any]:
        m = self.model
        return {"server": self.server, "server_version": self.server_version, "protocol": self.protocol,
                "auth": self.auth, "max_frame_bytes": self.max_frame_bytes,
                "model": {"identity": m.identity, "architecture": m.architecture, "dim": m.dim,
                          "input_width": m.input_width, "input_height": m.input_height}}


# ---- maps ----


@dataclass
class CreateMapReply:
    MESSAGE = "create_map"
    map: str = ""

    @classmethod
    def from_json(cls, header: Any) -> "CreateMapReply":
        return _parse(cls, header, lambda r: cls(r.string("map")))

    def to_json(self) -> Dict[str, Any]:
        return {"map": self.map, "created": True}


@dataclass
class DeleteMapReply:
    MESSAGE = "delete_map"
    map: str = ""

    @classmethod
    def from_json(cls, header: Any) -> "DeleteMapReply":
        return _parse(cls, header, lambda r: cls(r.string("map")))

    def to_json(self) -> Dict[str, Any]:
        return {"map": self.map, "deleted": True}


@dataclass
class RedescribeMapReply:
    MESSAGE = "redescribe_map"
    map: str = ""
    total: int = 0  # images to describe

    @classmethod
    def from_json(cls, header: Any) -> "RedescribeMapReply":
        return _parse(cls, header, lambda r: cls(r.string("map"), r.integer("total")))

    def to_json(self) -> Dict[str, Any]:
        return {"map": self.map, "started": True, "total": self.total}


@dataclass
class MapListing:
    """One map as list_maps reports it."""
    name: str = ""
    places: int = 0
    traversals: int = 0
    model_compatible: bool = True  # made by the server's model; otherwise it refuses queries and uploads

    def to_json(self) -> Dict[str, Any]:
        return {"name": self.name, "places": self.places, "traversals": self.traversals,
                "model_compatible": self.model_compatible}


@dataclass
class ListMapsReply:
    MESSAGE = "list_maps"
    maps: List[MapListing] = field(default_factory=list)  # in name order

    @classmethod
    def from_json(cls, header: Any) -> "ListMapsReply":
        return _parse(cls, header, lambda r: cls([
            MapListing(m.string("name"), m.integer("places"), m.integer("traversals"), m.boolean("model_compatible"))
            for m in r.objects("maps")]))

    def to_json(self) -> Dict[str, Any]:
        return {"maps": [m.to_json() for m in self.maps]}


@dataclass
class TraversalInfo:
    name: str = ""
    places: int = 0  # places stored in it
    first_seq: int = 0  # its lowest and highest seq
    last_seq: int = 0


@dataclass
class MapModel:
    """The model that made a map's descriptors."""
    identity: str = ""
    dim: int = 0
    compatible: bool = False  # the server runs that model


@dataclass
class KeptImages:
    """The images a map keeps (create_map's keep_images). Older servers: none."""
    kept: bool = False
    count: int = 0
    bytes: int = 0


@dataclass
class RedescribeProgress:
    state: str = ""  # "never", "running", "done", "failed: ..." or "stopped: ..."
    done: int = 0
    total: int = 0


@dataclass
class RerankInfo:
    """The second-stage vectors a map holds in memory. Older servers: none."""
    places: int = 0
    dim: int = 0
    bytes_per_place: int = 0


@dataclass
class IndexInfo:
    type: str = ""  # "flann_kdtree_forest"
    trees: int = 0
    checks: int = 0  # -1 = exact search
    points: int = 0
    state: str = ""  # "empty", "built from uploads", "loaded", "rebuilt (<why>)", "not loaded: model mismatch"
    unsaved_changes: bool = False


@dataclass
class MapInfoReply:
    MESSAGE = "map_info"
    name: str = ""
    places: int = 0
    created_at: float = 0.0  # Unix seconds
    traversals: List[TraversalInfo] = field(default_factory=list)
    model: MapModel = field(default_factory=MapModel)
    images: KeptImages = field(default_factory=KeptImages)
    redescribe: Optional[RedescribeProgress] = None  # older servers: none
    rerank: RerankInfo = field(default_factory=RerankInfo)
    index: IndexInfo = field(default_factory=IndexInfo)

    @classmethod
    def from_json(cls, header: Any) -> "MapInfoReply":
        def read(r):
            d = cls(r.string("name"), r.integer("places"), r.number("created_at"))
            d.traversals = [TraversalInfo(t.string("name"), t.integer("places"), t.integer("first_seq"), t.integer("last_seq"))
                            for t in r.objects("traversals")]
            m = r.obj("model")
            d.model = MapModel(m.string("identity"), m.small_int("dim"), m.boolean("compatible"))
            if r.has("images"):
                i = r.obj("images")
                d.images = KeptImages(i.boolean("kept"), i.integer("count"), i.integer("bytes"))
            if r.has("redescribe"):
                x = r.obj("redescribe")
                d.redescribe = RedescribeProgress(x.string("state"), x.integer("done"), x.integer("total"))
            if r.has("rerank"):
                x = r.obj("rerank")
                d.rerank = RerankInfo(x.integer("places"), x.small_int("dim"), x.small_int("bytes_per_place"))
            i = r.obj("index")
            d.index = IndexInfo(i.string("type"), i.small_int("trees"), i.small_int("checks"), i.integer("points"),
                                i.string("state"), i.boolean("unsaved_changes"))
            return d
        return _parse(cls, header, read)

    def to_json(self) -> Dict[str, Any]:
        i, x = self.index, self.rerank
        j = {"name": self.name, "places": self.places,
             "traversals": [{"name": t.name, "places": t.places, "first_seq": t.first_seq, "last_seq": t.last_seq}
                            for t in self.traversals],
             "created_at": self.created_at,
             "model": {"identity": self.model.identity, "dim": self.model.dim, "compatible": self.model.compatible},
             "images": {"kept": self.images.kept, "count": self.images.count, "bytes": self.images.bytes},
             "rerank": {"places": x.places, "dim": x.dim, "bytes_per_place": x.bytes_per_place},
             "index": {"type": i.type, "trees": i.trees, "checks": i.checks, "points": i.points, "state": i.state,
                       "unsaved_changes": i.unsaved_changes}}
        if self.redescribe is not None:
            d = self.redescribe
            j["redescribe"] = {"state": d.state, "done": d.done, "total": d.total}
        return j


# ---- stats ----


@dataclass
class InferenceStats:
    images: int = 0  # images described since start
    batches: int = 0  # forward passes since start
    mean_batch: float = 0.0  # images per forward pass
    queued: int = 0  # images waiting now
    rejected_overloaded: int = 0
    failures: int = 0
    workers: int = 0
    engine: str = ""  # "xnnpack" or "opencv"
    max_batch: int = 0


@dataclass
class Connections:
    open: int = 0  # connections now
    total: int = 0  # connections accepted since start


@dataclass
class StatsReply:
    MESSAGE = "stats"
    requests: Dict[str, int] = field(default_factory=dict)  # requests received, by message name
    errors: Dict[str, int] = field(default_factory=dict)  # error replies, by error code
    uptime_s: float = 0.0
    connections: Connections = field(default_factory=Connections)
    inflight: int = 0
    buffered_request_bytes: int = 0
    queued_reply_bytes: int = 0
    rss_bytes: Optional[int] = None  # where /proc tells it
    inference: InferenceStats = field(default_factory=InferenceStats)
    maps: int = 0
    model_identity: str = ""  # "model" on the wire

    @classmethod
    def from_json(cls, header: Any) -> "StatsReply":
        def read(r):
            s = cls(r.counters("requests"), r.counters("errors"), r.number("uptime_s"))
            c = r.obj("connections")
            s.connections = Connections(c.integer("open"), c.integer("total"))
            s.inflight = r.integer("inflight")
            s.buffered_request_bytes = r.integer("buffered_request_bytes")
            s.queued_reply_bytes = r.integer("queued_reply_bytes")
            if r.has("rss_bytes"):
                s.rss_bytes = r.integer("rss_bytes")
            i = r.obj("inference")
            s.inference = InferenceStats(i.integer("images"), i.integer("batches"), i.number("mean_batch"), i.integer("queued"),
                                         i.integer("rejected_overloaded"), i.integer("failures"), i.small_int("workers"),
                                         i.string("engine"), i.small_int("max_batch"))
            s.maps = r.integer("maps")
            s.model_identity = r.string("model")
            return s
        return _parse(cls, header, read)

    def to_json(self) -> Dict[str, Any]:
        i = self.inference
        j = {"requests": dict(self.requests), "errors": dict(self.errors), "uptime_s": self.uptime_s,
             "connections": {"open": self.connections.open, "total": self.connections.total},
             "inflight": self.inflight, "buffered_request_bytes": self.buffered_request_bytes,
             "queued_reply_bytes": self.queued_reply_bytes,
             "inference": {"images": i.images, "batches": i.batches, "mean_batch": i.mean_batch, "queued": i.queued,
                           "rejected_overloaded": i.rejected_overloaded, "failures": i.failures,
                           "workers": i.workers, "engine": i.engine, "max_batch": i.max_batch},
             "maps": self.maps, "model": self.model_identity}
        if self.rss_bytes is not None:
            j["rss_bytes"] = self.rss_bytes
        return j


# ---- places ----


@dataclass
class Place:
    """A stored place, as upload, query and query_sequence replies show it."""
    place_id: int = 0
    traversal: str = ""
    seq: int = 0  # position in its traversal
    name: str = ""  # the uploaded image's file name
    meta: Dict[str, Any] = field(default_factory=dict)  # the upload's meta (older servers: {})
    timestamp: Optional[float] = None  # Unix seconds, where the upload gave one

    @classmethod
    def _read(cls, r: _Reader) -> "Place":
        return cls(r.integer("place_id"), r.string("traversal"), r.integer("seq"), r.string("name"),
                   r.object_value("meta") if r.has("meta") else {},
                   r.number("timestamp") if r.has("timestamp") else None)

    def to_json(self) -> Dict[str, Any]:
        j = {"place_id": self.place_id, "traversal": self.traversal, "seq": self.seq, "name": self.name,
             "meta": self.meta}
        if self.timestamp is not None:
            j["timestamp"] = self.timestamp
        return j


@dataclass
class UploadReply:
    """The place's fields and "duplicate", in one object."""
    MESSAGE = "upload"
    place: Place = field(default_factory=Place)
    duplicate: bool = False  # the traversal already held this seq with the same image bytes (a retry)

    @classmethod
    def from_json(cls, header: Any) -> "UploadReply":
        return _parse(cls, header, lambda r: cls(Place._read(r), r.boolean("duplicate")))

    def to_json(self) -> Dict[str, Any]:
        return {**self.place.to_json(), "duplicate": self.duplicate}


@dataclass
class DeletePlacesReply:
    MESSAGE = "delete_places"
    map: str = ""
    traversal: str = ""
    deleted: int = 0  # places deleted

    @classmethod
    def from_json(cls, header: Any) -> "DeletePlacesReply":
        return _parse(cls, header, lambda r: cls(r.string("map"), r.string("traversal"), r.integer("deleted")))

    def to_json(self) -> Dict[str, Any]:
        return {"map": self.map, "traversal": self.traversal, "deleted": self.deleted}


# ---- queries ----


@dataclass
class Confidence:
    """The answer's confidence in its best candidate ("confidence", "accept": both or neither)."""
    probability: float = 0.0
    accept: bool = False


def _read_confidence(r: _Reader) -> Optional[Confidence]:
    if not r.has("confidence") and not r.has("accept"):
        return None
    return Confidence(r.probability("confidence"), r.boolean("accept"))


def _add_confidence(c: Optional[Confidence], j: Dict[str, Any]) -> Dict[str, Any]:
    if c is not None:
        j["confidence"] = c.probability
        j["accept"] = c.accept
    return j


@dataclass
class QueryCandidate:
    """The place's fields, "distance" and "score", in one object."""
    place: Place = field(default_factory=Place)
    distance: float = 0.0  # Euclidean descriptor distance: smaller is more similar
    score: float = 0.0  # what ranked it (lower is better); older servers: the distance

    def to_json(self) -> Dict[str, Any]:
        return {**self.place.to_json(), "distance": self.distance, "score": self.score}


@dataclass
class QueryReply:
    MESSAGE = "query"
    map: str = ""
    reranked: bool = False  # the shortlist was re-ranked with the second stage (older servers: false)
    candidates: List[QueryCandidate] = field(default_factory=list)  # best first
    confidence: Optional[Confidence] = None

    @classmethod
    def from_json(cls, header: Any) -> "QueryReply":
        def read(r):
            q = cls(r.string("map"), r.has("reranked") and r.boolean("reranked"))
            for c in r.objects("candidates"):
                distance = c.float32("distance")
                place = Place._read(c)
                q.candidates.append(QueryCandidate(place, distance, c.float32("score") if c.has("score") else distance))
            q.confidence = _read_confidence(r)
            return q
        return _parse(cls, header, read)

    def to_json(self) -> Dict[str, Any]:
        return _add_confidence(self.confidence, {"map": self.map, "reranked": self.reranked,
                                                 "candidates": [c.to_json() for c in self.candidates]})


@dataclass
class DescribeReply:
    """And a body of `dim` float32 values."""
    MESSAGE = "describe"
    dim: int = 0

    @classmethod
    def from_json(cls, header: Any) -> "DescribeReply":
        def read(r):
            dim = r.small_int("dim")
            if dim <= 0:
                r.fail("dim", "is not a positive number of floats")
            return cls(dim)
        return _parse(cls, header, read)

    def to_json(self) -> Dict[str, Any]:
        return {"dim": self.dim}


@dataclass
class SequenceCandidate:
    """The place's fields and the four below, in one object."""
    place: Place = field(default_factory=Place)
    distance: float = 0.0  # the newest frame's descriptor distance to it
    sequence_score: float = 0.0  # mean z-scored distance along the best path ending here (lower is better)
    velocity: float = 0.0  # that path's velocity, places per frame
    frames_matched: int = 0  # frames of the window that found a place on that path

    def to_json(self) -> Dict[str, Any]:
        return {**self.place.to_json(), "distance": self.distance, "sequence_score": self.sequence_score,
                "velocity": self.velocity, "frames_matched": self.frames_matched}


@dataclass
class ReturnedFrame:
    """How one frame lies in a query_sequence reply's body: "descriptor" (second_stage_bytes 0) or
    "described" (a descriptor, then second_stage_bytes of its second stage)."""
    bytes: int = 0  # 4 x dim, + second_stage_bytes
    second_stage_bytes: int = 0

    def to_json(self) -> Dict[str, Any]:
        if self.second_stage_bytes > 0:
            return {"type": "described", "bytes": self.bytes, "second_stage_bytes": self.second_stage_bytes}
        return {"type": "descriptor", "bytes": self.bytes}


@dataclass
class QuerySequenceReply:
    """And a body of the frames as `returned` lays them out."""
    MESSAGE = "query_sequence"
    map: str = ""
    frames: int = 0  # frames of the request
    dim: int = 0  # floats per descriptor
    min_velocity: float = 0.0  # "velocity": [min, max], as used
    max_velocity: float = 0.0
    fused_frames: int = 0  # frames scored over both stages (older servers: 0)
    candidates: List[SequenceCandidate] = field(default_factory=list)  # for the newest frame, best first
    returned: List[ReturnedFrame] = field(default_factory=list)  # one per frame; older servers: empty
    confidence: Optional[Confidence] = None

    @classmethod
    def from_json(cls, header: Any) -> "QuerySequenceReply":
        def read(r):
            q = cls(r.string("map"), r.integer("frames"))
            if q.frames < 1:
                r.fail("frames", "is not 1 or more")
            q.dim = r.small_int("dim")
            if q.dim <= 0:
                r.fail("dim", "is not a positive number of floats")
            q.min_velocity, q.max_velocity = r.numbers("velocity", 2)
            if r.has("fused_frames"):
                q.fused_frames = r.small_int("fused_frames")
                if not 0 <= q.fused_frames <= q.frames:
                    r.fail("fused_frames", f"is not 0 .. {q.frames} (the frames sent)")
            q.candidates = [SequenceCandidate(Place._read(c), c.float32("distance"), c.float32("sequence_score"),
                                              c.float32("velocity"), c.small_int("frames_matched"))
                            for c in r.objects("candidates")]
            if r.has("returned"):
                returned = r.objects("returned")
                if len(returned) != q.frames:
                    r.fail("returned", f"lists {len(returned)} frames, not the {q.frames} of 'frames'")
                own = 4 * q.dim  # a descriptor's bytes
                for x in returned:
                    kind = x.string("type")
                    f = ReturnedFrame(x.integer("bytes"))
                    if kind == "described":
                        f.second_stage_bytes = x.integer("second_stage_bytes")
                        if f.second_stage_bytes < 1:
                            x.fail("second_stage_bytes", "is not 1 or more")
                    elif kind != "descriptor":
                        x.fail("type", f'is "{kind}", not "descriptor" or "described"')
                    if f.bytes != own + f.second_stage_bytes:
                        x.fail("bytes", f"is {f.bytes}, not 4 x dim ({own})" +
                               (" + second_stage_bytes" if f.second_stage_bytes else ""))
                    q.returned.append(f)
            q.confidence = _read_confidence(r)
            return q
        return _parse(cls, header, read)

    def to_json(self) -> Dict[str, Any]:
        return _add_confidence(self.confidence, {
            "map": self.map, "frames": self.frames, "dim": self.dim, "velocity": [self.min_velocity, self.max_velocity],
            "fused_frames": self.fused_frames, "candidates": [c.to_json() for c in self.candidates],
            "returned": [f.to_json() for f in self.returned]})


# ---- errors ----


@dataclass
class ErrorReply:
    """An error frame's header: a stable code, and a message for people."""
    MESSAGE = "error"
    code: str = ""
    message: str = ""

    @classmethod
    def from_json(cls, header: Any) -> "ErrorReply":
        return _parse(cls, header, lambda r: cls(r.string("code"), r.string("message")))

    def to_json(self) -> Dict[str, Any]:
        return {"code": self.code, "message": self.message}


# Each message's reply type, by the message's name ("error": an error frame).
REPLIES: Dict[str, type] = {cls.MESSAGE: cls for cls in (
    HelloReply, CreateMapReply, ListMapsReply, MapInfoReply, DeleteMapReply, UploadReply, QueryReply, DescribeReply,
    StatsReply, DeletePlacesReply, QuerySequenceReply, RedescribeMapReply, ErrorReply)}


def parse_reply(message: str, header: Any):
    """`header` read as the reply to `message` (a name of REPLIES); ProtocolError where it does not fit."""
    return REPLIES[message].from_json(header)


__all__ = [cls.__name__ for cls in REPLIES.values()] + [
    "ModelInfo", "MapListing", "TraversalInfo", "MapModel", "KeptImages", "RedescribeProgress", "RerankInfo",
    "IndexInfo", "InferenceStats", "Connections", "Place", "Confidence", "QueryCandidate", "SequenceCandidate",
    "ReturnedFrame", "REPLIES", "parse_reply"]
