"""A hostile stand-in for revisitd: a real TCP listener on 127.0.0.1 (port 0) whose thread runs a
script against each connection, one at a time, speaking the frames of proto/PROTOCOL.md. Every
socket operation has a timeout and every script is bounded, so a test cannot hang on it."""

import json
import socket
import struct
import threading
from typing import Any, Callable, NamedTuple, Optional, Union

FRAME = struct.Struct(">4sBBHIII")  # magic, version, type, flags, request id, header length, body length
ERROR = 0x7F
RESPONSE = 0x80
SOCKET_TIMEOUT_S = 10.0  # a script's read or send that waits longer than this ends its connection


class Request(NamedTuple):
    type: int
    id: int
    header: Any
    body: bytes


class Peer:
    """The server's side of one connection. `stop` is set when the test is over."""

    def __init__(self, conn: socket.socket, stop: threading.Event):
        self.conn, self.stop = conn, stop

    def read_request(self) -> Request:
        magic, version, msg_type, _flags, request_id, hlen, blen = FRAME.unpack(self._read(FRAME.size))
        assert magic == b"RVST" and version == 1, "the client sent a frame that is not Revisit protocol 1"
        raw = self._read(hlen)
        return Request(msg_type, request_id, json.loads(raw) if raw else {}, self._read(blen))

    def _read(self, n: int) -> bytes:
        data = bytearray()
        while len(data) < n:
            chunk = self.conn.recv(n - len(data))
            if not chunk:
                raise ConnectionError("the client closed the connection")
            data += chunk
        return bytes(data)

    def send_frame(self, msg_type: int, request_id: int, header: Union[bytes, dict] = b"", body: bytes = b"",
                   header_len: Optional[int] = None, body_len: Optional[int] = None) -> None:
        """One frame; header_len and body_len announce other lengths than those sent."""
        raw = header if isinstance(header, bytes) else json.dumps(header).encode()
        hlen = len(raw) if header_len is None else header_len
        blen = len(body) if body_len is None else body_len
        self.conn.sendall(FRAME.pack(b"RVST", 1, msg_type, 0, request_id, hlen, blen) + raw)
        if body:
            self.conn.sendall(body)

    def reply(self, request: Request, header: Union[bytes, dict], body: bytes = b"") -> None:
        self.send_frame(request.type | RESPONSE, request.id, header, body)

    def wait_closed(self, seconds: float = SOCKET_TIMEOUT_S) -> bool:
        """Reads (and drops) what the client sends until it closes (or resets) the connection:
        True, or False when `seconds` pass first."""
        self.conn.settimeout(seconds)
        try:
            while self.conn.recv(65536):
                pass
        except socket.timeout:
            return False
        except ConnectionResetError:  # closed with our bytes unread
            pass
        return True

    def pause(self, seconds: float) -> bool:
        """Sleeps; False when the test is over."""
        return not self.stop.wait(seconds)


class HostileServer:
    def __init__(self, script: Callable[[Peer], None]):
        self.script = script
        self.stop = threading.Event()
        self.errors = []  # what a script raised other than a socket error (a broken test)
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listener.bind(("127.0.0.1", 0))
        self._listener.listen(8)
        self._listener.settimeout(0.05)
        self.address = "127.0.0.1:%d" % self._listener.getsockname()[1]
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self.stop.is_set():
            try:
                conn, _ = self._listener.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            conn.settimeout(SOCKET_TIMEOUT_S)
            try:
                self.script(Peer(conn, self.stop))
            except OSError:
                pass  # the client closed the connection: what it is meant to do
            except Exception as e:  # noqa: BLE001 (reported by close())
                self.errors.append(e)
            finally:
                conn.close()

    def close(self) -> None:
        self.stop.set()
        self._listener.close()
        self._thread.join(timeout=2 * SOCKET_TIMEOUT_S)
        assert not self._thread.is_alive(), "the hostile server's script did not end"
        assert not self.errors, f"the hostile server's script failed: {self.errors!r}"
