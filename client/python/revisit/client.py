"""A blocking connection to revisitd: frames, messages, errors (proto/PROTOCOL.md)."""

import json
import random
import socket
import ssl
import struct
import time
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence, Tuple, Union

MAGIC = b"RVST"
VERSION = 1
PROTOCOL = 1
DEFAULT_PORT = 7878
_HEADER = struct.Struct(">4sBBHIII")  # magic, version, type, flags, request id, header len, body len
_ERROR_TYPE = 0x7F
_RESPONSE_BIT = 0x80

HELLO, CREATE_MAP, LIST_MAPS, MAP_INFO, DELETE_MAP = 0x01, 0x02, 0x03, 0x04, 0x05
UPLOAD, QUERY, DESCRIBE, STATS, DELETE_PLACES, QUERY_SEQUENCE = 0x06, 0x07, 0x08, 0x09, 0x0A, 0x0B
REDESCRIBE_MAP = 0x0C

# Every stable code the server sends, then the client's own.
_CODES = [
    "bad_magic", "unsupported_version", "frame_too_large", "bad_request", "unknown_message",
    "unsupported_protocol", "unknown_map", "map_exists", "place_exists", "unknown_place", "bad_image",
    "bad_descriptor", "model_mismatch", "overloaded", "shutting_down", "storage_error", "internal",
    "unauthorized", "forbidden",
    "connection_failed", "connection_lost", "protocol_error",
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


class Client:
    """One connection to revisitd. Not thread-safe: use one per thread.

    address: "HOST:PORT" (default port 7878).
    token:   for a server started with --auth-file: sent in hello at once.
    tls:     None (plain TCP), True (TLS, the system's CAs), a CA file path, or an ssl.SSLContext.
    server_name: the name the server's certificate must carry (default: the host).
    overload_retries: pipelined uploads and queries refused as "overloaded" are resent up to this
    many times, 5 ms .. 640 ms apart (with jitter), before the error is reported.
    """

    def __init__(self, address: str = f"127.0.0.1:{DEFAULT_PORT}", token: Optional[str] = None,
                 tls: Union[None, bool, str, ssl.SSLContext] = None, server_name: Optional[str] = None,
                 timeout: float = 60.0, overload_retries: int = 8):
        host, port = _parse_address(address)
        self._token = token
        self.overload_retries = overload_retries
        self._next_id = 1
        self._buffer = b""
        try:
            sock = socket.create_connection((host, port), timeout=timeout)
        except OSError as e:
            _raise("connection_failed", f"cannot connect to {address}: {e}")
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if tls:
            if isinstance(tls, ssl.SSLContext):
                context = tls
            else:
                context = ssl.create_default_context(cafile=tls if isinstance(tls, str) else None)
                context.minimum_version = ssl.TLSVersion.TLSv1_2
            try:
                sock = context.wrap_socket(sock, server_hostname=server_name or host)
            except (ssl.SSLError, OSError) as e:
                sock.close()
                _raise("connection_failed", f"TLS handshake with {address} failed: {e}")
        self._sock = sock
        if token:
            self.hello()

    def close(self):
        self._sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ---- frames -------------------------------------------------------------------------

    def _send(self, msg_type: int, header: Dict[str, Any], body: bytes = b"") -> int:
        request_id = self._next_id
        self._next_id = (self._next_id + 1) & 0xFFFFFFFF or 1
        h = json.dumps(header, separators=(",", ":")).encode()
        try:
            self._sock.sendall(_HEADER.pack(MAGIC, VERSION, msg_type, 0, request_id, len(h), len(body)) + h + body)
        except OSError as e:
            _raise("connection_lost", f"cannot send to the server: {e}")
        return request_id

    def _read_exactly(self, n: int) -> bytes:
        while len(self._buffer) < n:
            try:
                chunk = self._sock.recv(max(65536, n - len(self._buffer)))
            except OSError as e:
                _raise("connection_lost", f"server connection failed: {e}")
            if not chunk:
                _raise("connection_lost", "server closed the connection")
            self._buffer += chunk
        out, self._buffer = self._buffer[:n], self._buffer[n:]
        return out

    def _receive(self) -> Tuple[int, int, Dict[str, Any], bytes]:
        magic, version, msg_type, _flags, request_id, hlen, blen = _HEADER.unpack(self._read_exactly(_HEADER.size))
        if magic != MAGIC or version != VERSION:
            _raise("protocol_error", "the server sent a frame that is not Revisit protocol 1")
        raw = self._read_exactly(hlen)
        body = self._read_exactly(blen)
        try:
            header = json.loads(raw) if raw else {}
        except ValueError:
            _raise("protocol_error", "the server sent a header that is not JSON")
        return msg_type, request_id, header, body

    def call(self, msg_type: int, header: Dict[str, Any], body: bytes = b"") -> Tuple[Dict[str, Any], bytes]:
        """Sends one request and waits for its answer: (header, body). Raises RevisitError."""
        request_id = self._send(msg_type, header, body)
        while True:
            t, rid, h, b = self._receive()
            if t == _ERROR_TYPE and rid in (request_id, 0):
                _raise(h.get("code", "internal"), h.get("message", "unknown error"))
            if rid == request_id:
                return h, b

    def _pipeline(self, count: int, make: Callable[[int], Tuple[int, Dict[str, Any], bytes]],
                  answer: Callable[[int, Optional[RevisitError], Dict[str, Any], bytes], None], window: int):
        """Up to `window` requests in flight; answers in any order; overloaded ones resent later."""
        pending: Dict[int, int] = {}
        attempts: Dict[int, int] = {}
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
                pending[self._send(*make(i))] = i
            if not pending:
                time.sleep(max(0.0, retry[0][0] - time.monotonic()))
                continue
            t, rid, h, b = self._receive()
            if rid not in pending:
                if t == _ERROR_TYPE:
                    _raise(h.get("code", "internal"), h.get("message", "unknown error"))
                continue
            i = pending.pop(rid)
            if t == _ERROR_TYPE:
                code = h.get("code", "internal")
                if code == "overloaded" and attempts.get(i, 0) < self.overload_retries:
                    n = attempts[i] = attempts.get(i, 0) + 1
                    delay = 0.005 * (1 << min(n - 1, 7)) * random.uniform(0.5, 1.0)
                    retry.append((time.monotonic() + delay, i))
                    continue
                answer(i, error_class(code)(h.get("message", ""), code), h, b)
            else:
                answer(i, None, h, b)

    # ---- messages -----------------------------------------------------------------------

    def hello(self, client_name: str = "revisit-python") -> Dict[str, Any]:
        header: Dict[str, Any] = {"client": client_name, "protocol": PROTOCOL}
        if self._token:
            header["token"] = self._token
        return self.call(HELLO, header)[0]

    def create_map(self, name: str, keep_images: bool = False) -> None:
        """keep_images: the server stores each upload's image, so that redescribe_map can move
        the map to another model later."""
        h: Dict[str, Any] = {"map": name}
        if keep_images:
            h["keep_images"] = True
        self.call(CREATE_MAP, h)

    def redescribe_map(self, name: str) -> int:
        """Starts re-describing a map's kept images with the server's current model (progress in
        map_info(name)["redescribe"]). Returns the number of images to describe."""
        return self.call(REDESCRIBE_MAP, {"map": name})[0]["total"]

    def delete_map(self, name: str) -> None:
        self.call(DELETE_MAP, {"map": name})

    def list_maps(self) -> List[Dict[str, Any]]:
        return self.call(LIST_MAPS, {})[0]["maps"]

    def map_info(self, name: str) -> Dict[str, Any]:
        return self.call(MAP_INFO, {"map": name})[0]

    def stats(self) -> Dict[str, Any]:
        return self.call(STATS, {})[0]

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
        return UploadResult(self.call(UPLOAD, self._upload_header(map_name, traversal, name, seq, timestamp, meta),
                                      image)[0])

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
            r = UploadResult(h) if error is None else UploadResult(error=error)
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
        return self.call(DELETE_PLACES, h)[0]["deleted"]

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
        `time_window` filter inside the search (see _filters)."""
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

        def answer(i, error, header, _b):
            if error is not None:
                out[i] = error
                return
            for c in header["candidates"]:
                c["reranked"] = header.get("reranked", False)  # as `revisit query --json` prints it
            out[i] = header["candidates"]

        self._pipeline(len(images), lambda i: (QUERY, h, images[i]), answer, window)
        return out

    def query_descriptor(self, map_name: str, descriptor: Sequence[float], k: int = 10,
                         exclude_traversals: Iterable[str] = (), traversals: Iterable[str] = (),
                         max_distance: Optional[float] = None, near=None, time_window=None) -> List[Dict[str, Any]]:
        h = self._query_header(map_name, k, exclude_traversals, traversals, max_distance, near, time_window)
        h["descriptor"] = True
        return self.call(QUERY, h, encode_descriptor(list(descriptor)))[0]["candidates"]

    def describe(self, image: bytes, as_array: bool = False):
        """The image's descriptor (a list of floats, or a numpy array with as_array=True)."""
        return decode_descriptor(self.call(DESCRIBE, {}, image)[1], as_array)

    def query_sequence(self, map_name: str, frames: Sequence[Union[bytes, Sequence[float]]], k: int = 10,
                       velocity: Tuple[float, float] = (0.5, 2.0), exclude_traversals: Iterable[str] = (),
                       traversals: Iterable[str] = (), near=None,
                       time_window=None) -> Tuple[List[Dict[str, Any]], List[List[float]]]:
        """Sequence query: frames oldest first, each encoded image bytes or a descriptor returned
        earlier. Returns (candidates for the newest frame, with sequence_score, velocity and
        frames_matched; every frame's descriptor, oldest first)."""
        listed, body = [], b""
        for f in frames:
            if isinstance(f, (bytes, bytearray)):
                data, kind = bytes(f), "image"
            else:
                data, kind = encode_descriptor(list(f)), "descriptor"
            listed.append({"type": kind, "bytes": len(data)})
            body += data
        h: Dict[str, Any] = {"map": map_name, "k": k, "velocity": list(velocity), "frames": listed}
        if exclude_traversals:
            h["exclude_traversals"] = list(exclude_traversals)
        if traversals:
            h["traversals"] = list(traversals)
        self._filters(h, near, time_window)
        out: List[Any] = [None]

        def answer(_i, error, header, b):
            if error is not None:
                raise error
            out[0] = (header, b)

        self._pipeline(1, lambda _i: (QUERY_SEQUENCE, h, body), answer, 1)
        header, b = out[0]
        dim = header["dim"]
        values = decode_descriptor(b)
        if len(values) != dim * len(frames):
            _raise("protocol_error", "query_sequence answer does not carry one descriptor per frame")
        return header["candidates"], [values[i * dim:(i + 1) * dim] for i in range(len(frames))]


class SequenceWindow:
    """A robot's rolling window: push(image) queries with the last `frames` frames ending at this
    one, sending earlier frames as the descriptors the server returned (one forward pass per
    frame). A failed push leaves the window as it was."""

    def __init__(self, client: Client, map_name: str, frames: int = 5, **options):
        self.client, self.map_name, self.frames, self.options = client, map_name, max(1, frames), options
        self._past: List[List[float]] = []

    def push(self, frame: Union[bytes, Sequence[float]]) -> List[Dict[str, Any]]:
        candidates, descriptors = self.client.query_sequence(self.map_name, self._past + [frame], **self.options)
        self._past = (self._past + [descriptors[-1]])[-(self.frames - 1):] if self.frames > 1 else []
        return candidates

    def clear(self) -> None:
        self._past = []

    def __len__(self) -> int:
        return len(self._past)


__all__ = ["Client", "SequenceWindow", "UploadResult", "RevisitError", "error_class", "encode_descriptor",
           "decode_descriptor"] + [_class_name(c) for c in _CODES]
