"""What a sample stream sends: its batches, serialized straight from the stored chunks
(``sample_response``), within the credit its client grants (``Credit``: flow control)."""

import asyncio

from flappy_dist.proto import replay_pb2
from flappy_dist.replay.protocol import fill_tensor
from flappy_dist.replay.server.table import Table

MAX_CREDIT = 1 << 40  # items a sample stream's client may have granted and not taken


class CreditError(ValueError):
    """A sample stream's client granted credit that is not a count of items."""


class Credit:
    """The items a sample stream's client has granted and the server not yet drawn: a batch
    is drawn only within it (``take``); the client's later requests add to it (``read``)."""

    def __init__(self, items: int):
        self.items = items
        self.closed = False  # the client half-closed: it grants no more
        self.error: str | None = None
        self._changed = asyncio.Event()

    async def read(self, requests) -> None:
        """Add each later request's credit, until the client half-closes."""
        try:
            async for request in requests:
                if not 0 < request.credit <= MAX_CREDIT - self.items:
                    self.error = (
                        f"a sample stream's request granted credit {request.credit}: grant "
                        f"from 1 item to {MAX_CREDIT:,} held at once"
                    )
                    return
                self.items += request.credit
                self._changed.set()
        finally:
            self.closed = True
            self._changed.set()

    async def take(self, count: int) -> bool:
        """Wait until ``count`` items are granted and take them; False once the client
        half-closed with fewer left. CreditError for a malformed grant."""
        while self.items < count and self.error is None:
            if self.closed:
                return False
            self._changed.clear()
            await self._changed.wait()
        if self.error is not None:
            raise CreditError(self.error)
        self.items -= count
        return True


class CodebookSent:
    """How much of its table's codebook one sample stream has sent."""

    size = 0


def _field_header(number: int, length: int) -> bytes:
    """The key and length of a length-delimited protobuf field, serialized (two varints)."""
    header = bytearray()
    for value in ((number << 3) | 2, length):
        while value >= 0x80:
            header.append(value & 0x7F | 0x80)
            value >>= 7
        header.append(value)
    return bytes(header)


# SampleResponse's fields of rows: BatchParts' attributes, by name
_BIG_FIELDS = {
    part: replay_pb2.SampleResponse.DESCRIPTOR.fields_by_name[name].number
    for part, name in (
        ("forms", "forms"),
        ("mask", "mask"),
        ("codes", "codes"),
        ("escapes", "escapes"),
        ("data", "row_data"),
        ("sizes", "row_sizes"),
    )
}


_FIELDS = replay_pb2.SampleResponse.DESCRIPTOR.fields_by_name["fields"].number  # a map:
# entries of key 1, value 2
_TENSOR_DATA = replay_pb2.Tensor.DESCRIPTOR.fields_by_name["data"].number


def sample_response(table: Table, draw, sent: CodebookSent) -> bytes:
    """A SampleResponse, serialized. The megabyte of stored rows (a sequence table's raw fields)
    goes from the stored chunks into the message in one copy, appended as serialized fields
    (setting them on the message and serializing would copy them three times more: join, set,
    serialize)."""
    parts = table.parts(draw)
    size = table.codebook.size if table.codebook else 0  # after the draw: codes are below it
    sig = table.signature
    head = replay_pb2.SampleResponse(
        items=draw.items,
        window=sig.window,
        horizon=sig.horizon,
        row_shape=sig.field(sig.coded).shape if sig.coded else (),
        stacked=sig.stacked or "",
        coded=sig.coded if sig.sequence and sig.coded else "",
        codebook_start=sent.size,
    )
    if sig.coded:  # the codes this stream was not sent yet (none: still the dtype)
        fill_tensor(head.codebook, table.codebook.values(sent.size, size))
    sent.size = size
    for name, values in draw.fields.items():
        fill_tensor(head.fields[name], values)
    out = [head.SerializeToString()]
    for part, number in _BIG_FIELDS.items():
        views = getattr(parts, part)
        if length := sum(map(len, views)):
            out.append(_field_header(number, length))
            out.extend(views)
    for name, views in table.sequence_views(draw).items():  # entries of `fields`, appended
        field = sig.field(name)
        shape = (draw.items, sig.sequence.length, *field.shape)
        data = sum(view.nbytes for view in views)
        tensor = replay_pb2.Tensor(dtype=field.dtype.str, shape=shape).SerializeToString()
        tensor += _field_header(_TENSOR_DATA, data)
        key = name.encode()
        entry = _field_header(1, len(key)) + key + _field_header(2, len(tensor) + data) + tensor
        out += [_field_header(_FIELDS, len(entry) + data), entry, *views]
    return b"".join(out)
