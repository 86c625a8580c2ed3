"""Python client for revisitd, the Revisit place-recognition map server.

    import revisit
    client = revisit.Client("127.0.0.1:7878")
    client.create_map("campus")
    client.upload("campus", "day1", jpeg_bytes, name="img0.jpg", seq=0)
    for c in client.query("campus", query_jpeg, k=5):
        print(c["name"], c["distance"])

Standard library only. The protocol is documented in proto/PROTOCOL.md.
"""

from . import replies  # the typed replies: revisit.replies.QueryReply.from_json(header), ...
from .client import (
    Client,
    SequenceWindow,
    SequenceResult,
    DescribedFrame,
    UploadResult,
    RevisitError,
    error_class,
    decode_descriptor,
    encode_descriptor,
)
from .client import *  # noqa: F401,F403  (the error classes, one per protocol code)
from .client import __all__ as _client_all

__all__ = list(_client_all)
__version__ = "0.1.0"
