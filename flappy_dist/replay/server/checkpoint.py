"""Checkpoints of the replay server: tables (chunks, items, limiter counters) and parameters.

A checkpoint is one file of records, each ``kind (4 bytes) | length (8) | payload | crc32 (4)``,
ending with a DONE record: no size limit (Reverb's fail past 2 GB), a checksum per record, and
a truncated file is recognisably incomplete. It is written to a temporary name, flushed to disk
and renamed, so a crash never leaves a half-written checkpoint under a real name. Loading reads
and checks the whole file before anything is built from it: a bad file is reported and skipped,
never half-loaded.
"""

import json
import os
import pathlib
import struct
import time
import zlib

import numpy as np

from flappy_dist.replay.storage.forms import rows_from_arrays
from flappy_dist.replay.storage.parts import NAMES

SUFFIX = ".fdckpt"
_HEADER = struct.Struct("<4sQ")
_CRC = struct.Struct("<I")
# 4: each chunk's rows in its form (codebook, lz4, raw); 3 (read too): all coded against the
# table's codebook; 2: lz4 blocks, before 2026-12-17
FORMAT = 4
READS = (3, 4)


class CorruptCheckpoint(ValueError):
    """A checkpoint file that is truncated, fails a checksum or does not fit this server."""


def _record(out, kind: bytes, *parts: bytes) -> None:
    payload_length = sum(len(p) for p in parts)
    out.write(_HEADER.pack(kind, payload_length))
    crc = 0
    for part in parts:
        out.write(part)
        crc = zlib.crc32(part, crc)
    out.write(_CRC.pack(crc))


def _json(value) -> bytes:
    text = json.dumps(value).encode()
    return struct.pack("<I", len(text)) + text


def write(directory, snapshots: list[dict], params: tuple) -> pathlib.Path:
    """Write a checkpoint of table snapshots (``Table.snapshot()``) and params; return its path."""
    directory = pathlib.Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    # one clock reading: a name of two readings that straddle a second sorted before the
    # checkpoint written just before it, and a restart restored that older one
    now = time.time_ns()
    stamp = time.strftime("%Y%m%dT%H%M%S", time.localtime(now // 10**9))
    name = f"{stamp}-{now % 10**9:09d}{SUFFIX}"
    final = directory / name
    temporary = directory / f".{name}.tmp"
    try:
        _write_records(temporary, snapshots, params)
        os.replace(temporary, final)
    except BaseException:  # a full disk, an interrupt: no partial file left behind
        temporary.unlink(missing_ok=True)
        raise
    return final


def _write_records(temporary: pathlib.Path, snapshots: list[dict], params: tuple) -> None:
    records = 0
    with open(temporary, "wb") as out:
        _record(out, b"HEAD", _json({"format": FORMAT, "tables": [s["name"] for s in snapshots]}))
        records += 1
        for snap in snapshots:
            kept_apart = ("episodes", "items", "item_fields", "item_selection", "codebook")
            meta = {k: v for k, v in snap.items() if k not in kept_apart}
            meta["codebook"] = snap["codebook"].dtype.str
            _record(out, b"TABL", _json(meta), snap["codebook"].tobytes())
            records += 1
            for episode in snap["episodes"]:
                meta = {k: v for k, v in episode.items() if k != "chunks"}
                meta["chunks"] = len(episode["chunks"])
                _record(out, b"EPIS", _json(meta))
                records += 1
                for first_step, steps, rows, values in episode["chunks"]:
                    held = {f"value:{n}": v for n, v in (values or {}).items()}
                    arrays = {**{f"rows:{n}": v for n, v in rows.arrays().items()}, **held}
                    head = {"first_step": first_step, "steps": steps, "values": values is not None}
                    head |= {"form": NAMES[rows.form], "layout": rows.layout}
                    _arrays_record(out, b"CHNK", head, arrays)
                    records += 1
            ids, steps, times = snap["items"]
            columns = {"episode": ids, "step": steps, "times_sampled": times}
            columns |= {f"selection:{n}": v for n, v in snap.get("item_selection", {}).items()}
            arrays = {**columns, **{f"value:{n}": v for n, v in snap["item_fields"].items()}}
            _arrays_record(out, b"ITEM", {}, arrays)
            records += 1
        version, blob, metadata = params
        _record(out, b"PARA", _json({"version": version, "metadata": metadata}), blob)
        _record(out, b"DONE", _json({"records": records + 2}))
        out.flush()
        os.fsync(out.fileno())


def _arrays_record(out, kind: bytes, head: dict, arrays: dict[str, np.ndarray]) -> None:
    """A record of ``head`` (JSON) and named arrays, their layout in the head."""
    head = {**head, "arrays": [[n, v.dtype.str, list(v.shape)] for n, v in arrays.items()]}
    _record(out, kind, _json(head), *(np.ascontiguousarray(v).tobytes() for v in arrays.values()))


def _read_arrays(payload: memoryview) -> tuple[dict, dict[str, np.ndarray]]:
    """The head and arrays of a record that ``_arrays_record`` wrote."""
    head, rest = _split_json(payload)
    arrays, offset = {}, 0
    for name, dtype, shape in head["arrays"]:
        dtype = np.dtype(dtype)
        size = dtype.itemsize * int(np.prod(shape, dtype=np.int64))
        arrays[name] = np.frombuffer(bytes(rest[offset : offset + size]), dtype).reshape(shape)
        offset += size
    return head, arrays


def _values(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {n[len("value:") :]: v for n, v in arrays.items() if n.startswith("value:")}


def _rows(head: dict, arrays: dict[str, np.ndarray], version: int, book_dtype):
    """A CHNK record's rows in their form; format 3's, all coded against the codebook (its
    arrays unprefixed, the row layout read off them)."""
    if version == 3:
        steps = max(1, head["steps"])
        layout = {"mask_bytes": len(arrays["mask"]) // steps, "value_bytes": book_dtype.itemsize}
        return rows_from_arrays("codebook", arrays, layout)
    rows = {n[len("rows:") :]: v for n, v in arrays.items() if n.startswith("rows:")}
    try:
        return rows_from_arrays(head["form"], rows, head["layout"])
    except (ValueError, KeyError, TypeError) as error:
        raise CorruptCheckpoint(f"a chunk's rows do not read back: {error}") from None


def _read_records(data: memoryview):
    position = 0
    while position < len(data):
        if position + _HEADER.size > len(data):
            raise CorruptCheckpoint(f"truncated at byte {position}: a record header is cut off")
        kind, length = _HEADER.unpack_from(data, position)
        start = position + _HEADER.size
        end = start + length
        if end + _CRC.size > len(data):
            raise CorruptCheckpoint(f"truncated at byte {position}: a {kind!r} record is cut off")
        payload = data[start:end]
        (crc,) = _CRC.unpack_from(data, end)
        if zlib.crc32(payload) != crc:
            raise CorruptCheckpoint(f"checksum mismatch in the {kind!r} record at byte {position}")
        yield kind, payload
        position = end + _CRC.size


def _split_json(payload: memoryview) -> tuple[dict, memoryview]:
    (length,) = struct.unpack_from("<I", payload)
    return json.loads(bytes(payload[4 : 4 + length])), payload[4 + length :]


def read(path) -> tuple[list[dict], tuple]:
    """The snapshots and params in a checkpoint; CorruptCheckpoint if it is not whole."""
    data = memoryview(pathlib.Path(path).read_bytes())
    snapshots: list[dict] = []
    params = None
    version = None
    done = False
    count = 0
    for kind, payload in _read_records(data):
        count += 1
        if done:
            raise CorruptCheckpoint("records after the end record")
        if kind == b"HEAD":
            head, _ = _split_json(payload)
            version = head.get("format")
            if version not in READS:
                raise CorruptCheckpoint(f"format {version} is not one of {READS}")
        elif kind == b"TABL":
            meta, codebook = _split_json(payload)
            codebook = np.frombuffer(bytes(codebook), meta["codebook"])
            snapshots.append({**meta, "codebook": codebook, "episodes": []})
        elif kind == b"EPIS":
            meta, _ = _split_json(payload)
            meta["chunks"] = []
            snapshots[-1]["episodes"].append(meta)
        elif kind == b"CHNK":
            head, arrays = _read_arrays(payload)
            rows = _rows(head, arrays, version, snapshots[-1]["codebook"].dtype)
            values = _values(arrays) if head["values"] else None
            snapshots[-1]["episodes"][-1]["chunks"].append(
                (head["first_step"], head["steps"], rows, values)
            )
        elif kind == b"ITEM":
            _, arrays = _read_arrays(payload)
            snapshots[-1]["items"] = (arrays["episode"], arrays["step"], arrays["times_sampled"])
            snapshots[-1]["item_fields"] = _values(arrays)
            selection = {
                n.split(":")[1]: v for n, v in arrays.items() if n.startswith("selection:")
            }
            if selection:  # checkpoints before priorities (2026-12-17) have none
                snapshots[-1]["item_selection"] = selection
        elif kind == b"PARA":
            meta, blob = _split_json(payload)
            params = (meta["version"], bytes(blob), meta["metadata"])
        elif kind == b"DONE":
            if _split_json(payload)[0]["records"] != count:
                raise CorruptCheckpoint("the end record counts other records than the file holds")
            done = True
        else:
            raise CorruptCheckpoint(f"unknown record kind {kind!r}")
    if not done:
        raise CorruptCheckpoint("truncated: the end record is missing")
    return snapshots, params


def newest_valid(directory, report) -> tuple[pathlib.Path, list[dict], tuple] | None:
    """The newest checkpoint in ``directory`` that reads whole; ``report`` hears of bad ones."""
    directory = pathlib.Path(directory)
    for path in sorted(directory.glob(f"*{SUFFIX}"), reverse=True):
        try:
            snapshots, params = read(path)
        except (CorruptCheckpoint, OSError, ValueError, KeyError, IndexError) as error:
            report(f"skipping checkpoint {path}: {error}")
            continue
        return path, snapshots, params
    return None
