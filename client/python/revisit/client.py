"""A blocking connection to revisitd: frames, messages, errors (proto/PROTOCOL.md)."""

import json
import math
import random
import socket
import ssl
import struct
import time
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence, Tuple, Union

from . import replies

MAGIC = b"RVST"
VERSION = 1
PROTOCOL = 1
DEFAULT_PORT = 7878
_HEADER = struct.Struct(">4sBBHIII")  # magic, version, type, flags, request id, header len, body len
_ERROR_TYPE = 0x7F
_RESPONSE_BIT = 0x80
DEFAULT_TIMEOUT = 60.0  # seconds: the deadline of one call (connect, send, the whole answer)
# Largest reply frame (20 + header + body bytes) the client reads. Not the server's hello
# `max_frame_bytes`: that bounds requests, while a reply's header grows with k x meta and with
# the number of maps and traversals (list_maps, map_info), whatever the server's limit.
DEFAULT_MAX_REPLY_BYTES = 64 << 20

HELLO, CREATE_MAP, LIST_MAPS, MAP_INFO, DELETE_MAP = 0x01, 0x02, 0x03, 0x04, 0x05
UPLOAD, QUERY, DESCRIBE, STATS, DELETE_PLACES, QUERY_SEQUENCE = 0x06, 0x07, 0x08, 0x09, 0x0A, 0x0B
REDESCRIBE_MAP = 0x0C
_NAMES = {HELLO: "hello", CREATE_MAP: "create_map", LIST_MAPS: "list_maps", MAP_INFO: "map_info",
          DELETE_MAP: "delete_map", UPLOAD: "upload", QUERY: "query", DESCRIBE: "describe", STATS: "stats",
          DELETE_PLACES: "delete_places", QUERY_SEQUENCE: "query_sequence", REDESCRIBE_MAP: "redescribe_map"}

# Every stable code the server sends, then the client's own.
_CODES = [
    "bad_magic", "unsupported_version", "frame_too_large", "bad_request", "unknown_message",
    "unsupported_protocol", "unknown_map", "map_exists", "place_exists", "unknown_place", "bad_image",
    "bad_descriptor", "model_mismatch", "overloaded", "shutting_down", "storage_error", "internal",
    "unauthorized", "forbidden", "unavailable", "quota_exceeded",
    "connection_failed", "connection_lost", "protocol_error", "timeout",
]


class RevisitError(Exception):
    """A request failed; `code` is the protocol's stable error code (or a client-side one)."""

    code = "error"

    def __init__(self, message: str, code: Optional[str] = None):
        super().__init__(message)
        if code is not None:
            self.code = code


def _class_name(code: str) -> str:
    return "".join(part.capitalize() for part in code.split("_"))


_CLASSES: Dict[str, type] = {}
for _code in _CODES:
    _CLASSES[_code] = type(_class_name(_code), (RevisitError,), {"code": _code, "__doc__": f"Error code '{_code}'."})
    globals()[_class_name(_code)] = _CLASSES[_code]


def error_class(code: str) -> type:
    """The exception class raised for `code` (RevisitError for a code this client does not know)."""
    return _CLASSES.get(code, RevisitError)


def _raise(code: str, message: str):
    raise error_class(code)(message, code)


def encode_descriptor(values: Sequence[float]) -> bytes:
    """Little-endian float32, as the protocol sends descriptors."""
    return struct.pack("<%df" % len(values), *values)


def decode_descriptor(body: bytes, as_array: bool = False):
    if len(body) % 4:
        _raise("protocol_error", "descriptor body is not a whole number of floats")
    if as_array:
        import numpy  # optional dependency

        return numpy.frombuffer(body, dtype="<f4").astype(numpy.float32)
    return list(struct.unpack("<%df" % (len(body) // 4), body))


# ---- replies: JSON headers and their fields ------------------------------------------------


def _reject_constant(name: str):
    raise ValueError(f"{name} is not a JSON number")


def _parse_header(raw: bytes) -> Dict[str, Any]:
    """A frame's JSON header (empty means {}); anything else than a JSON object is protocol_error."""
    if not raw:
        return {}
    try:
        header = json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
    except RecursionError:
        _raise("protocol_error", "the server sent a header nested too deeply")
    except ValueError as e:  # UnicodeDecodeError and json.JSONDecodeError are ValueErrors
        _raise("protocol_error", f"the server sent a header that is not UTF-8 JSON: {e}")
    if type(header) is not dict:
        _raise("protocol_error", f"the server sent a header that is {_json_kind(header)}, not a JSON object")
    return header


def _json_kind(value: Any) -> str:
    kinds = {dict: "an object", list: "an array", str: "a string", bool: "a boolean", int: "an integer",
             float: "a number", type(None): "null"}
    return kinds.get(type(value), type(value).__name__)


def _bad(reply: str, path: str, why: str):
    """A reply that does not fit the request or its body, in the words of replies.py's readers."""
    _raise("protocol_error", f"malformed {reply} reply from the server: '{path}' {why}")


def _typed(sent_type: int, header: Dict[str, Any]):
    """The header read as the typed reply of its message (revisit.replies: strict, naming the
    field); a message this client does not know is passed through as it came."""
    cls = replies.REPLIES.get(_NAMES.get(sent_type, ""))
    return cls.from_json(header) if cls else header


def _candidates(reply: "replies.QueryReply", with_reranked: bool = True) -> List[Dict[str, Any]]:
    """A query's candidates as dicts (the protocol's fields); the answer's confidence in its best
    candidate goes onto candidates[0] (where the reply has one)."""
    out = [dict(c.to_json(), reranked=reply.reranked) if with_reranked else c.to_json() for c in reply.candidates]
    return _with_confidence(reply.confidence, out)


def _with_confidence(confidence: Optional["replies.Confidence"], candidates: List[Dict[str, Any]]):
    if candidates and confidence is not None:
        candidates[0]["confidence"] = confidence.probability
        candidates[0]["accept"] = confidence.accept
    return candidates


def _error_from(header: Dict[str, Any]) -> RevisitError:
    """The RevisitError an error frame carries (protocol_error if it carries none)."""
    error = replies.ErrorReply.from_json(header)
    if not error.code:
        _bad("error", "code", "is empty")
    return error_class(error.code)(error.message, error.code)


def _check_descriptors(body: bytes, dim: int, count: int, reply: str) -> None:
    """The body must hold `count` descriptors of the `dim` floats the reply's header announced."""
    if dim < 1 or len(body) != 4 * dim * count:
        _bad(reply, "dim", f"is {dim}, but the body holds {len(body)} bytes, not {count} x 4 x dim")


def _parse_address(address: str) -> Tuple[str, int]:
    host, sep, port = address.rpartition(":")
    if not sep:
        return address, DEFAULT_PORT
    try:
        return host.strip("[]"), int(port)
    except ValueError:
        _raise("bad_request", f"server address must be HOST:PORT, not {address!r}")


class UploadResult(dict):
    """An upload's answer: the stored place (place_id, traversal, seq, name, meta, ...) and
    `duplicate`; or, from upload_many, `error` (a RevisitError) when that upload failed."""

    @property
    def ok(self) -> bool:
        return "error" not in self


class _Deadline:
    """When one call (or one pipelined request) must be over, and what it was, for the message."""

    def __init__(self, seconds: float, what: str):
        self.seconds, self.what = seconds, what
        self.at = time.monotonic() + seconds

    def left(self) -> float:
        return self.at - time.monotonic()

    def message(self) -> str:
        return f"{self.what} did not finish within the client's timeout of {self.seconds:g} s"


def _tls_context(tls: Union[bool, str, ssl.SSLContext]) -> ssl.SSLContext:
    if isinstance(tls, ssl.SSLContext):
        return tls
    context = ssl.create_default_context(cafile=tls if isinstance(tls, str) else None)
    context.minimum_version = ssl.TLSVersion.TLSv1_2
    return context


def _connect(host: str, port: int, address: str, deadline: _Deadline) -> socket.socket:
    """A TCP connection to the first of the host's addresses that accepts one, before the deadline
    (name resolution is the system resolver's)."""
    try:
        addresses = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except OSError as e:
        _raise("connection_failed", f"cannot connect to {address}: {e}")
    error: Optional[OSError] = None
    for family, kind, proto, _name, sockaddr in addresses:
        left = deadline.left()
        if left <= 0:
            break
        sock = socket.socket(family, kind, proto)
        try:
            sock.settimeout(left)
            sock.connect(sockaddr)
            return sock
        except OSError as e:  # socket.timeout included
            sock.close()
            error = e
    if error is None or isinstance(error, socket.timeout):
        _raise("timeout", deadline.message())
    _raise("connection_failed", f"cannot connect to {address}: {error}")


def _start_tls(sock: socket.socket, context: ssl.SSLContext, server_name: str, address: str,
               deadline: _Deadline) -> ssl.SSLSocket:
    try:
        sock.settimeout(max(deadline.left(), 1e-6))
        return context.wrap_socket(sock, server_hostname=server_name)
    except socket.timeout:
        sock.close()
        _raise("timeout", deadline.message())
    except OSError as e:  # ssl.SSLError included
        sock.close()
        _raise("connection_failed", f"TLS handshake with {address} failed: {e}")


class Client:
    """One connection to revisitd. Not thread-safe: use one per thread.

    address: "HOST:PORT" (default port 7878).
    token:   for a server started with --auth-file: sent in hello at once.
    tls:     None (plain TCP), True (TLS, the system's CAs), a CA file path, or an ssl.SSLContext.
    server_name: the name the server's certificate must carry (default: the host).
    timeout: seconds (default 60) that one call may take in all: connecting (TCP, TLS, the token's
    hello), sending the request and receiving its whole answer, whatever the server sends meanwhile;
    in pipelined calls each request from its sending. Past it: revisit.Timeout, and the connection
    is closed. The attribute `timeout` may be changed between calls.
    max_reply_bytes: the largest reply frame read (default 64 MiB); a larger announced one raises
    revisit.ProtocolError before anything is allocated, and the connection is closed.
    overload_retries: pipelined uploads and queries refused as "overloaded" are resent up to this
    many times, 5 ms .. 640 ms apart (with jitter), before the error is reported.
    """

    def __init__(self, address: str = f"127.0.0.1:{DEFAULT_PORT}", token: Optional[str] = None,
                 tls: Union[None, bool, str, ssl.SSLContext] = None, server_name: Optional[str] = None,
                 timeout: float = DEFAULT_TIMEOUT, overload_retries: int = 8,
                 max_reply_bytes: int = DEFAULT_MAX_REPLY_BYTES):
        if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not 0 < timeout < math.inf:
            raise ValueError(f"timeout must be a positive number of seconds, not {timeout!r}")
        host, port = _parse_address(address)
        self.timeout = float(timeout)
        self.max_reply_bytes = max_reply_bytes
        self._token = token
        self.overload_retries = overload_retries
        self._next_id = 1
        self._closed: Optional[str] = None  # why the connection was closed
        context = _tls_context(tls) if tls else None
        deadline = _Deadline(self.timeout, f"connecting to {address}")
        self._sock = _connect(host, port, address, deadline)
        if context:
            self._sock = _start_tls(self._sock, context, server_name or host, address, deadline)
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if token:
            self._hello("revisit-python", deadline)

    def close(self):
        self._closed = self._closed or "closed by the caller"
        self._sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ---- frames -------------------------------------------------------------------------

    def _fail(self, code: str, message: str):
        """Closes the connection (its stream cannot be trusted any more) and raises `code`."""
        self._closed = message
        self._sock.close()
        _raise(code, message)

    def _time_left(self, deadline: _Deadline) -> float:
        left = deadline.left()
        if left <= 0:
            self._fail("timeout", deadline.message())
        return left

    def _send(self, msg_type: int, header: Dict[str, Any], body: bytes, deadline: _Deadline) -> int:
        if self._closed:
            _raise("connection_lost", f"the connection to the server is closed: {self._closed}")
        request_id = self._next_id
        self._next_id = (self._next_id + 1) & 0xFFFFFFFF or 1
        h = json.dumps(header, separators=(",", ":")).encode()
        self._send_all(_HEADER.pack(MAGIC, VERSION, msg_type, 0, request_id, len(h), len(body)) + h, deadline)
        self._send_all(body, deadline)
        return request_id

    def _send_all(self, data: bytes, deadline: _Deadline) -> None:
        view = memoryview(data)
        while view:
            try:
                self._sock.settimeout(self._time_left(deadline))
                view = view[self._sock.send(view):]
            except socket.timeout:
                self._fail("timeout", deadline.message())
            except OSError as e:
                self._fail("connection_lost", f"cannot send to the server: {e}")

    def _read_exactly(self, n: int, deadline: _Deadline) -> bytearray:
        """n bytes, read straight into one buffer of that size (linear in n)."""
        buffer = bytearray(n)
        view, got = memoryview(buffer), 0
        while got < n:
            try:
                self._sock.settimeout(self._time_left(deadline))
                k = self._sock.recv_into(view[got:])
            except socket.timeout:
                self._fail("timeout", deadline.message())
            except OSError as e:
                self._fail("connection_lost", f"server connection failed: {e}")
            if not k:
                self._fail("connection_lost", "server closed the connection")
            got += k
        return buffer

    def _receive(self, deadline: _Deadline) -> Tuple[int, int, bytes, bytes]:
        """The next frame: (type, request id, raw header, body). Its lengths are checked against
        max_reply_bytes before anything else is read."""
        prefix = self._read_exactly(_HEADER.size, deadline)
        magic, version, msg_type, _flags, request_id, hlen, blen = _HEADER.unpack(prefix)
        if magic != MAGIC or version != VERSION:
            self._fail("protocol_error", "the server sent a frame that is not Revisit protocol 1")
        if _HEADER.size + hlen + blen > self.max_reply_bytes:
            self._fail("protocol_error", f"the server announced a frame of {_HEADER.size + hlen + blen} bytes "
                       f"({hlen} header, {blen} body bytes), more than the client's limit of "
                       f"{self.max_reply_bytes} (max_reply_bytes)")
        raw = self._read_exactly(hlen, deadline)
        return msg_type, request_id, raw, bytes(self._read_exactly(blen, deadline))

    def _deadline(self, msg_type: int, what: str = "") -> _Deadline:
        return _Deadline(self.timeout, what or _NAMES.get(msg_type, f"request type 0x{msg_type:02x}"))

    @staticmethod
    def _check_answer(sent_type: int, msg_type: int, request_id: int) -> None:
        if msg_type not in (sent_type | _RESPONSE_BIT, _ERROR_TYPE):
            _raise("protocol_error", f"the server answered request {request_id} "
                   f"({_NAMES.get(sent_type, sent_type)}) with message type 0x{msg_type:02x}")

    def call(self, msg_type: int, header: Dict[str, Any], body: bytes = b"") -> Tuple[Dict[str, Any], bytes]:
        """Sends one request and waits for its answer: (header, body), the header as the server
        sent it once it has read as its message's reply (revisit.replies). Raises RevisitError;
        the whole call must end within `timeout` seconds."""
        return self._call(msg_type, header, body, self._deadline(msg_type))[::2]

    def _typed_call(self, msg_type: int, header: Dict[str, Any], body: bytes = b"") -> Tuple[Any, bytes]:
        """As call, with the answer as its typed reply (revisit.replies): (reply, body)."""
        return self._call(msg_type, header, body, self._deadline(msg_type))[1:]

    def _call(self, msg_type: int, header: Dict[str, Any], body: bytes,
              deadline: _Deadline) -> Tuple[Dict[str, Any], Any, bytes]:
        """(header, typed reply, body)."""
        request_id = self._send(msg_type, header, body, deadline)
        while True:  # answers to other (earlier, abandoned) requests are skipped
            t, rid, raw, b = self._receive(deadline)
            if rid == request_id or (rid == 0 and t == _ERROR_TYPE):  # id 0: about the connection
                h, typed, error = self._answer(msg_type, t, rid, raw)
                if error:
                    raise error
                return h, typed, b

    def _pipeline(self, count: int, make: Callable[[int], Tuple[int, Dict[str, Any], bytes]],
                  answer: Callable[[int, Optional[RevisitError], Dict[str, Any], bytes], None], window: int):
        """Up to `window` requests in flight; answers in any order; overloaded ones resent later.
        Each request must be answered within `timeout` of its first sending."""
        pending: Dict[int, Tuple[int, int]] = {}  # request id -> (item, message type)
        attempts: Dict[int, int] = {}
        deadlines: Dict[int, _Deadline] = {}
        retry: List[Tuple[float, int]] = []
        sent = 0
        while sent < count or pending or retry:
            while len(pending) < max(1, window):
                retry.sort()
                if retry and retry[0][0] <= time.monotonic():
                    _, i = retry.pop(0)
                elif sent < count:
                    i, sent = sent, sent + 1
                else:
                    break
                msg_type, header, body = make(i)
                what = _NAMES.get(msg_type, "request") + (f" {i + 1} of {count}" if count > 1 else "")
                deadline = deadlines.setdefault(i, self._deadline(msg_type, what))
                pending[self._send(msg_type, header, body, self._first(deadlines, pending, deadline))] = (i, msg_type)
            if not pending:
                time.sleep(max(0.0, retry[0][0] - time.monotonic()))
                continue
            t, rid, raw, b = self._receive(self._first(deadlines, pending))
            if rid not in pending:
                if rid == 0 and t == _ERROR_TYPE:  # about the connection, not one request
                    raise self._answer(0, t, rid, raw)[2]
                continue  # an answer to an earlier, abandoned request
            i, msg_type = pending.pop(rid)
            _, h, error = self._answer(msg_type, t, rid, raw)
            if error and error.code == "overloaded" and attempts.get(i, 0) < self.overload_retries:
                n = attempts[i] = attempts.get(i, 0) + 1
                delay = 0.005 * (1 << min(n - 1, 7)) * random.uniform(0.5, 1.0)
                retry.append((time.monotonic() + delay, i))
                continue
            deadlines.pop(i, None)  # answered: its deadline is no longer needed
            answer(i, error, h, b)

    def _answer(self, sent_type: int, msg_type: int, request_id: int,
                raw: bytes) -> Tuple[Dict[str, Any], Any, Optional[RevisitError]]:
        """An answer's header, its typed reply, and the error it carries: the server's, or the
        protocol_error that a malformed answer is (that request's failure alone: the stream is intact)."""
        try:
            self._check_answer(sent_type, msg_type, request_id)
            header = _parse_header(raw)
            if msg_type == _ERROR_TYPE:
                return header, None, _error_from(header)
            return header, _typed(sent_type, header), None
        except RevisitError as e:
            return {}, None, e

    @staticmethod
    def _first(deadlines: Dict[int, _Deadline], pending: Dict[int, Tuple[int, int]],
               also: Optional[_Deadline] = None) -> _Deadline:
        """The earliest deadline of the requests in flight (and `also`)."""
        candidates = [deadlines[i] for i, _ in pending.values()] + ([also] if also else [])
        return min(candidates, key=lambda d: d.at)

    # ---- messages -----------------------------------------------------------------------

    # Each returns the protocol's fields as replies.py reads them (its to_json): fields an older
    # server did not send have their defaults, fields this client does not know are left out.

    def hello(self, client_name: str = "revisit-python") -> Dict[str, Any]:
        return self._hello(client_name, self._deadline(HELLO))

    def _hello(self, client_name: str, deadline: _Deadline) -> Dict[str, Any]:
        header: Dict[str, Any] = {"client": client_name, "protocol": PROTOCOL}
        if self._token:
            header["token"] = self._token
        return self._call(HELLO, header, b"", deadline)[1].to_json()

    def create_map(self, name: str, keep_images: bool = False) -> None:
        """keep_images: the server stores each upload's image, so that redescribe_map can move
        the map to another model later."""
        h: Dict[str, Any] = {"map": name}
        if keep_images:
            h["keep_images"] = True
        self._typed_call(CREATE_MAP, h)

    def redescribe_map(self, name: str) -> int:
        """Starts re-describing a map's kept images with the server's current model (progress in
        map_info(name)["redescribe"]). Returns the number of images to describe."""
        return self._typed_call(REDESCRIBE_MAP, {"map": name})[0].total

    def delete_map(self, name: str) -> None:
        self._typed_call(DELETE_MAP, {"map": name})

    def list_maps(self) -> List[Dict[str, Any]]:
        return self._typed_call(LIST_MAPS, {})[0].to_json()["maps"]

    def map_info(self, name: str) -> Dict[str, Any]:
        return self._typed_call(MAP_INFO, {"map": name})[0].to_json()

    def stats(self) -> Dict[str, Any]:
        return self._typed_call(STATS, {})[0].to_json()

    @staticmethod
    def _upload_header(map_name: str, traversal: str, name: str, seq: Optional[int], timestamp: Optional[float],
                       meta: Optional[Dict[str, Any]]) -> Dict[str, Any]:
        h: Dict[str, Any] = {"map": map_name, "traversal": traversal, "name": name, "meta": meta or {}}
        if seq is not None:
            h["seq"] = seq
        if timestamp is not None:
            h["timestamp"] = timestamp
        return h

    def upload(self, map_name: str, traversal: str, image: bytes, name: str = "", seq: Optional[int] = None,
               timestamp: Optional[float] = None, meta: Optional[Dict[str, Any]] = None) -> UploadResult:
        """Stores one image as a place (acknowledged after its commit). With a seq the upload is
        retry-safe: the same image again is answered with duplicate=True."""
        header = self._upload_header(map_name, traversal, name, seq, timestamp, meta)
        return UploadResult(self._typed_call(UPLOAD, header, image)[0].to_json())

    def upload_many(self, map_name: str, places: Sequence[Dict[str, Any]], window: int = 16,
                    progress: Optional[Callable[[int, int, UploadResult], None]] = None) -> List[UploadResult]:
        """Pipelined uploads. Each place is a dict with traversal, image and optionally name,
        seq, timestamp, meta. Returns one UploadResult per place, in input order; a failed one
        carries `error`. progress(done, total, result) is called as answers arrive."""
        results: List[Optional[UploadResult]] = [None] * len(places)
        done = [0]

        def make(i):
            p = places[i]
            return (UPLOAD, self._upload_header(map_name, p["traversal"], p.get("name", ""), p.get("seq"),
                                                p.get("timestamp"), p.get("meta")), p["image"])

        def answer(i, error, h, _b):
            r = UploadResult(h.to_json()) if error is None else UploadResult(error=error)
            results[i] = r
            done[0] += 1
            if progress:
                progress(done[0], len(places), r)

        self._pipeline(len(places), make, answer, window)
        return results  # type: ignore[return-value]

    def delete_places(self, map_name: str, traversal: str, seq: Optional[int] = None) -> int:
        h: Dict[str, Any] = {"map": map_name, "traversal": traversal}
        if seq is not None:
            h["seq"] = seq
        return self._typed_call(DELETE_PLACES, h)[0].deleted

    @staticmethod
    def _filters(h: Dict[str, Any], near, time_window) -> Dict[str, Any]:
        """near: (x, y, radius_m), or {"x", "y", "radius"} / {"lat", "lon", "radius"};
        time_window: (from, to) in Unix seconds, either may be None."""
        if near is not None:
            h["near"] = dict(near) if isinstance(near, dict) else {"x": near[0], "y": near[1], "radius": near[2]}
        if time_window is not None:
            t = {}
            if time_window[0] is not None:
                t["from"] = time_window[0]
            if time_window[1] is not None:
                t["to"] = time_window[1]
            h["time"] = t
        return h

    def _query_header(self, map_name: str, k: int, exclude_traversals, traversals, max_distance, near=None,
                      time_window=None, rerank: bool = True, shortlist: Optional[int] = None) -> Dict[str, Any]:
        h: Dict[str, Any] = {"map": map_name, "k": k}
        if not rerank:
            h["rerank"] = False
        if shortlist is not None:
            h["shortlist"] = shortlist
        if exclude_traversals:
            h["exclude_traversals"] = list(exclude_traversals)
        if traversals:
            h["traversals"] = list(traversals)
        if max_distance is not None:
            h["max_distance"] = max_distance
        return self._filters(h, near, time_window)

    def query(self, map_name: str, image: bytes, k: int = 10, exclude_traversals: Iterable[str] = (),
              traversals: Iterable[str] = (), max_distance: Optional[float] = None, near=None,
              time_window=None, rerank: bool = True, shortlist: Optional[int] = None) -> List[Dict[str, Any]]:
        """Ranked candidates, best first: dicts with name, traversal, place_id, seq, distance, score,
        reranked, meta (and timestamp when set). `score` ranked them: the fused re-ranking score where the
        server re-ranked its shortlist (the default, `rerank`), else the distance. `near` and
        `time_window` filter inside the search (see _filters).

        The first candidate also has `confidence` (the calibrated probability that it is a true
        revisit) and `accept` (whether that reaches the model's acceptance threshold, chosen for 99%
        precision) where the server gives them: a re-ranked query with its default shortlist, on a
        model whose sidecar is calibrated; not with rerank=False, another shortlist, or by descriptor."""
        result = self.query_many(map_name, [image], k, exclude_traversals, traversals, max_distance, window=1,
                                 near=near, time_window=time_window, rerank=rerank, shortlist=shortlist)[0]
        if isinstance(result, RevisitError):
            raise result
        return result

    def query_many(self, map_name: str, images: Sequence[bytes], k: int = 10, exclude_traversals: Iterable[str] = (),
                   traversals: Iterable[str] = (), max_distance: Optional[float] = None,
                   window: int = 16, near=None, time_window=None, rerank: bool = True,
                   shortlist: Optional[int] = None) -> List[Union[List[Dict[str, Any]], RevisitError]]:
        """Pipelined queries; per image its candidates or the RevisitError it got, in input order."""
        h = self._query_header(map_name, k, exclude_traversals, traversals, max_distance, near, time_window, rerank,
                               shortlist)
        out: List[Any] = [None] * len(images)

        def answer(i, error, reply, _b):
            # Each candidate carries the reply's `reranked`, as `revisit query --json` prints it.
            out[i] = error if error is not None else _candidates(reply)

        self._pipeline(len(images), lambda i: (QUERY, h, images[i]), answer, window)
        return out

    def query_descriptor(self, map_name: str, descriptor: Sequence[float], k: int = 10,
                         exclude_traversals: Iterable[str] = (), traversals: Iterable[str] = (),
                         max_distance: Optional[float] = None, near=None, time_window=None) -> List[Dict[str, Any]]:
        h = self._query_header(map_name, k, exclude_traversals, traversals, max_distance, near, time_window)
        h["descriptor"] = True
        return _candidates(self._typed_call(QUERY, h, encode_descriptor(list(descriptor)))[0], with_reranked=False)

    def describe(self, image: bytes, as_array: bool = False):
        """The image's descriptor (a list of floats, or a numpy array with as_array=True)."""
        reply, body = self._typed_call(DESCRIBE, {}, image)
        _check_descriptors(body, reply.dim, 1, "describe")
        return decode_descriptor(body, as_array)

    def query_sequence(self, map_name: str, frames: Sequence[Union[bytes, "DescribedFrame", Sequence[float]]],
                       k: int = 10, velocity: Tuple[float, float] = (0.5, 2.0), exclude_traversals: Iterable[str] = (),
                       traversals: Iterable[str] = (), near=None, time_window=None) -> "SequenceResult":
        """Sequence query: frames oldest first, each encoded image bytes, a DescribedFrame a reply
        returned (its descriptor and second stage: scored over both stages, as an image is, with
        no forward pass), or a plain descriptor (scored by its 128-d distance alone). Returns a
        SequenceResult, which unpacks as (candidates for the newest frame, with sequence_score,
        velocity and frames_matched; every frame's descriptor, oldest first) and also has every
        frame as a DescribedFrame to send back (`frames`), `confidence`, `accept` and `fused_frames`."""
        listed, body = [], b""
        for f in frames:
            if isinstance(f, (bytes, bytearray)):
                data, entry = bytes(f), {"type": "image"}
            elif isinstance(f, DescribedFrame) and f.second_stage:
                data = encode_descriptor(f.descriptor) + f.second_stage
                entry = {"type": "described", "second_stage_bytes": len(f.second_stage)}
            else:
                data = encode_descriptor(list(f.descriptor if isinstance(f, DescribedFrame) else f))
                entry = {"type": "descriptor"}
            listed.append({**entry, "bytes": len(data)})
            body += data
        # Every frame comes back with its second stage, for the next window.
        h: Dict[str, Any] = {"map": map_name, "k": k, "velocity": list(velocity), "frames": listed,
                             "second_stage": True}
        if exclude_traversals:
            h["exclude_traversals"] = list(exclude_traversals)
        if traversals:
            h["traversals"] = list(traversals)
        self._filters(h, near, time_window)
        out: List[Any] = [None]

        def answer(_i, error, reply, b):
            if error is not None:
                raise error
            out[0] = (reply, b)

        self._pipeline(1, lambda _i: (QUERY_SEQUENCE, h, body), answer, 1)
        reply, b = out[0]
        if reply.frames != len(frames):
            _bad("query_sequence", "frames", f"is {reply.frames}, not the {len(frames)} sent")
        confidence = reply.confidence
        return SequenceResult(_with_confidence(confidence, [c.to_json() for c in reply.candidates]),
                              _returned_frames(reply, b), None if confidence is None else confidence.probability,
                              confidence is not None and confidence.accept, reply.fused_frames)


def _returned_frames(reply: "replies.QuerySequenceReply", body: bytes) -> List["DescribedFrame"]:
    """The frames a query_sequence reply's body holds, as its `returned` lays them out (a
    descriptor, or a descriptor and its second stage: the reader checked each entry against dim);
    without it (an older server), one descriptor of `dim` floats per frame."""
    dim, count = reply.dim, reply.frames
    if not reply.returned:
        _check_descriptors(body, dim, count, "query_sequence")
        values = decode_descriptor(body)
        return [DescribedFrame(values[i * dim:(i + 1) * dim]) for i in range(count)]
    frames, offset = [], 0
    for i, r in enumerate(reply.returned):
        if offset + r.bytes > len(body):
            _bad("query_sequence", "returned", f"runs past the body of {len(body)} bytes at frame {i}")
        frames.append(DescribedFrame(decode_descriptor(body[offset:offset + 4 * dim]),
                                     body[offset + 4 * dim:offset + r.bytes]))
        offset += r.bytes
    if offset != len(body):
        _bad("query_sequence", "returned", f"adds up to {offset} bytes, the body has {len(body)}")
    return frames


class DescribedFrame:
    """One frame as a query_sequence reply returned it: `descriptor` (floats) and `second_stage`
    (the server's stored form, opaque bytes: 8 + 7680 for the shipped model; b"" where the frame had
    none). Given back to query_sequence (or SequenceWindow.push), it is sent as a "described" frame
    and scored over both stages without a forward pass; without a second stage, as a plain
    descriptor. A second stage that is not the running model's is refused (BadDescriptor)."""

    __slots__ = ("descriptor", "second_stage")

    def __init__(self, descriptor: Sequence[float], second_stage: bytes = b""):
        self.descriptor = list(descriptor)
        self.second_stage = bytes(second_stage)

    def __eq__(self, other) -> bool:
        return (isinstance(other, DescribedFrame) and self.descriptor == other.descriptor and
                self.second_stage == other.second_stage)

    def __repr__(self) -> str:
        return f"DescribedFrame({len(self.descriptor)} floats, {len(self.second_stage)} bytes of second stage)"


class SequenceResult(tuple):
    """A query_sequence answer. Unpacks as (candidates, descriptors), as it always did, and has:
    candidates   for the newest frame, best first; candidates[0] carries confidence and accept too
    descriptors  every frame's descriptor, oldest first
    frames       every frame as a DescribedFrame (descriptor and second stage), to send back
    second_stages  every frame's second stage (b"" where none)
    confidence   the calibrated probability that candidates[0] is a true revisit, or None: given
                 only when every frame was scored over both stages, on a model calibrated for it
    accept       whether confidence reaches the model's acceptance threshold (False without one)
    fused_frames frames scored over both stages (the others by their 128-d distance alone)"""

    def __new__(cls, candidates: List[Dict[str, Any]], frames: List[DescribedFrame], confidence: Optional[float],
                accept: bool, fused_frames: int):
        self = super().__new__(cls, (candidates, [f.descriptor for f in frames]))
        self.frames = frames
        self.second_stages = [f.second_stage for f in frames]
        self.confidence = None if confidence is None else float(confidence)
        self.accept = accept
        self.fused_frames = fused_frames
        return self

    @property
    def candidates(self) -> List[Dict[str, Any]]:
        return self[0]

    @property
    def descriptors(self) -> List[List[float]]:
        return self[1]


class SequenceWindow:
    """A robot's rolling window: push(image) queries with the last `frames` frames ending at this
    one, sending earlier frames as the server returned them, descriptor and second stage
    (described frames): one forward pass per frame, and every frame still scored over both stages,
    so that answers carry a confidence where the model is calibrated (candidates[0]["accept"]).
    A failed push leaves the window as it was. `last` is the last successful push's
    SequenceResult (confidence, accept, fused_frames, frames), None before the first."""

    def __init__(self, client: Client, map_name: str, frames: int = 5, **options):
        self.client, self.map_name, self.frames, self.options = client, map_name, max(1, frames), options
        self._past: List[DescribedFrame] = []
        self.last: Optional[SequenceResult] = None

    def push(self, frame: Union[bytes, DescribedFrame, Sequence[float]]) -> List[Dict[str, Any]]:
        """frame: encoded image bytes, a DescribedFrame, or a plain descriptor (without a second
        stage that frame is scored by its 128-d distance alone, and windows holding it have no
        confidence)."""
        result = self.client.query_sequence(self.map_name, self._past + [frame], **self.options)
        self._past = (self._past + [result.frames[-1]])[-(self.frames - 1):] if self.frames > 1 else []
        self.last = result
        return result.candidates

    def clear(self) -> None:
        self._past = []

    def __len__(self) -> int:
        return len(self._past)


__all__ = ["Client", "SequenceWindow", "SequenceResult", "DescribedFrame", "UploadResult", "RevisitError", "error_class", "encode_descriptor",
           "decode_descriptor", "DEFAULT_TIMEOUT", "DEFAULT_MAX_REPLY_BYTES"] + [_class_name(c) for c in _CODES]
