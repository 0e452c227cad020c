"""Which record batches of an Arrow IPC file have compressed bodies, read from the file's footer and message headers
without reading a body. pyarrow decompresses a batch (allocating its full size) as soon as it is read and has no
option to refuse compression, so a reader that must bound its memory asks first (prep never compresses).

Hand-written flatbuffer reads of the Arrow format (format/File.fbs, Message.fbs): Footer.recordBatches is a vector
of Block structs {offset: long, metaDataLength: int, bodyLength: long}; each block starts with the continuation
marker 0xFFFFFFFF, the metadata length and a Message table whose header (a RecordBatch table) has field 3,
``compression``, only when the body is compressed."""

from __future__ import annotations

MAGIC = b"ARROW1"
CONTINUATION = b"\xff\xff\xff\xff"
HEADER_RECORD_BATCH = 3          # MessageHeader union: NONE, Schema, DictionaryBatch, RecordBatch, ...
HEADER_DICTIONARY_BATCH = 2
BLOCK_BYTES = 24                 # Block: offset (8), metaDataLength (4), padding (4), bodyLength (8)
MAX_FOOTER_BYTES = 64 << 20      # a shard of 100 000 batches has a footer of ~2.4 MB


class MalformedIPC(ValueError):
    pass


def _u(buf: bytes, pos: int, size: int, signed: bool = False) -> int:
    if pos < 0 or pos + size > len(buf):
        raise MalformedIPC(f"an offset points outside its buffer ({pos} of {len(buf)})")
    return int.from_bytes(buf[pos:pos + size], "little", signed=signed)


def _field(buf: bytes, table: int, index: int) -> int | None:
    """Absolute position of field ``index`` of the flatbuffer table at ``table``; None when the field is absent."""
    vtable = table - _u(buf, table, 4, signed=True)
    vt_bytes = _u(buf, vtable, 2)
    slot = 4 + 2 * index
    if slot + 2 > vt_bytes:
        return None
    off = _u(buf, vtable + slot, 2)
    return table + off if off else None


def _indirect(buf: bytes, pos: int) -> int:
    return pos + _u(buf, pos, 4)


def _record_batch_blocks(footer: bytes) -> list[tuple[int, int]]:
    """(offset, metadata length) of every record batch and dictionary batch listed in a Footer flatbuffer."""
    root = _indirect(footer, 0)
    out = []
    for index in (2, 3):         # Footer: version, schema, dictionaries, recordBatches
        f = _field(footer, root, index)
        if f is None:
            continue
        vec = _indirect(footer, f)
        n = _u(footer, vec, 4)
        if n > len(footer) // BLOCK_BYTES:
            raise MalformedIPC(f"the footer lists {n} blocks in {len(footer)} bytes")
        for k in range(n):
            b = vec + 4 + k * BLOCK_BYTES
            out.append((_u(footer, b, 8, signed=True), _u(footer, b + 8, 4, signed=True)))
    return out


def _is_compressed(message: bytes) -> bool:
    """Whether a Message flatbuffer is a (dictionary) record batch with a compressed body."""
    root = _indirect(message, 0)
    kind = _field(message, root, 1)
    if kind is None or message[kind] not in (HEADER_RECORD_BATCH, HEADER_DICTIONARY_BATCH):
        return False
    header = _field(message, root, 2)
    if header is None:
        raise MalformedIPC("a record batch message without its header")
    batch = _indirect(message, header)
    if message[kind] == HEADER_DICTIONARY_BATCH:   # DictionaryBatch: id, data (a RecordBatch), isDelta
        data = _field(message, batch, 1)
        if data is None:
            return False
        batch = _indirect(message, data)
    return _field(message, batch, 3) is not None


def _read(f, n: int, offset: int) -> bytes:
    b = f.read_at(n, offset)
    return b if isinstance(b, bytes) else b.to_pybytes()


def batch_blocks(f, size: int) -> list[tuple[int, int]]:
    """(offset, metadata length) of every (dictionary) record batch of the IPC file ``f`` (a pyarrow random-access
    file of ``size`` bytes), from its footer, each inside the file; MalformedIPC when the footer is not what the
    format says. A batch's body starts at offset + metadata length."""
    if size < 2 * len(MAGIC) + 4 + 4:
        raise MalformedIPC(f"{size} bytes is too short for an Arrow IPC file")
    tail = _read(f, 10, size - 10)
    if tail[4:] != MAGIC:
        raise MalformedIPC("no ARROW1 magic at the end")
    flen = _u(tail, 0, 4, signed=True)
    if flen <= 0 or flen > min(MAX_FOOTER_BYTES, size - 18):
        raise MalformedIPC(f"footer length {flen} in a file of {size} bytes")
    blocks = _record_batch_blocks(_read(f, flen, size - 10 - flen))
    for offset, meta_len in blocks:
        if offset < 8 or meta_len < 8 or offset + meta_len > size:
            raise MalformedIPC(f"a block at {offset} (+{meta_len}) outside the file of {size} bytes")
    return blocks


def compressed_batches(f, size: int) -> int:
    """How many batches of the IPC file ``f`` (a pyarrow random-access file of ``size`` bytes) are compressed;
    MalformedIPC when its footer or a message header is not what the format says."""
    n = 0
    for offset, meta_len in batch_blocks(f, size):
        head = _read(f, meta_len, offset)
        start = 8 if head[:4] == CONTINUATION else 4   # the pre-1.0 format has no continuation marker
        try:
            compressed = _is_compressed(head[start:])
        except (IndexError, ValueError) as e:  # an offset of the flatbuffer that points outside its message
            raise MalformedIPC(f"the message header at {offset} is not a flatbuffer ({e})") from None
        n += compressed
    return n
