"""TFRecord files and tf.train.Example protos without TensorFlow.

A record is: uint64 length (little endian), uint32 masked CRC-32C of the length bytes, the data,
uint32 masked CRC-32C of the data. An Example is Features{map<string, Feature>}; a Feature holds a
BytesList (1), FloatList (2) or Int64List (3). Both CRCs are checked; a bad one is a SampleError
naming the file and byte offset.
"""

from __future__ import annotations

import struct
from pathlib import Path

import google_crc32c
import numpy as np

from ..infra.errors import SampleError


def masked_crc(data: bytes) -> int:
    crc = google_crc32c.value(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def record_offsets(path: Path) -> list[int]:
    """Byte offset of every record from the framing alone. Where the framing breaks (a truncated file,
    a bad length CRC) the broken record's offset is the last one: reading it raises the reason."""
    offsets = []
    size = Path(path).stat().st_size
    with open(path, "rb") as f:
        pos = 0
        while pos < size:
            offsets.append(pos)
            head = f.read(12)
            if len(head) < 12 or masked_crc(head[:8]) != struct.unpack("<I", head[8:])[0]:
                break
            pos += 12 + struct.unpack("<Q", head[:8])[0] + 4
            if pos > size:
                break
            f.seek(pos)
    return offsets


def read_record(path: Path, offset: int) -> bytes:
    """The data of the record at `offset`, both CRCs checked."""
    with open(path, "rb") as f:
        f.seek(offset)
        head = f.read(12)
        if len(head) < 12:
            raise SampleError(f"{path}: truncated record header at byte {offset}")
        (length,) = struct.unpack("<Q", head[:8])
        if masked_crc(head[:8]) != struct.unpack("<I", head[8:])[0]:
            raise SampleError(f"{path}: length CRC mismatch at byte {offset}")
        data, tail = f.read(length), f.read(4)
    if len(data) < length or len(tail) < 4:
        raise SampleError(f"{path}: truncated record at byte {offset}")
    if masked_crc(data) != struct.unpack("<I", tail)[0]:
        raise SampleError(f"{path}: data CRC mismatch in the record at byte {offset}")
    return data


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = result = 0
    while True:
        b = buf[i]
        i += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, i
        shift += 7


def _fields(buf: bytes):
    """(field number, wire type, value) of one protobuf message; value is bytes for wire type 2."""
    i = 0
    while i < len(buf):
        key, i = _varint(buf, i)
        num, wt = key >> 3, key & 7
        if wt == 0:
            v, i = _varint(buf, i)
        elif wt == 1:
            v, i = buf[i:i + 8], i + 8
        elif wt == 2:
            n, i = _varint(buf, i)
            v, i = buf[i:i + n], i + n
        elif wt == 5:
            v, i = buf[i:i + 4], i + 4
        else:
            raise ValueError(f"unsupported protobuf wire type {wt}")
        yield num, wt, v


def _feature(buf: bytes):
    for num, _, payload in _fields(buf):
        if num == 1:  # BytesList
            return [v for n, _, v in _fields(payload) if n == 1]
        if num == 2:  # FloatList, packed or not
            vals = []
            for n, wt, v in _fields(payload):
                vals.extend(np.frombuffer(v, "<f4").tolist() if wt in (2, 5) else [])
            return np.asarray(vals, np.float32)
        if num == 3:  # Int64List, packed or not
            vals = []
            for n, wt, v in _fields(payload):
                if wt == 0:
                    vals.append(v)
                else:
                    j = 0
                    while j < len(v):
                        x, j = _varint(v, j)
                        vals.append(x)
            return np.asarray([x - (1 << 64) if x >= 1 << 63 else x for x in vals], np.int64)
    return []


def parse_example(data: bytes) -> dict:
    """tf.train.Example bytes -> {key: list of bytes | float32 array | int64 array}."""
    out = {}
    try:
        for num, _, features in _fields(data):
            if num != 1:
                continue
            for n, _, entry in _fields(features):
                if n != 1:
                    continue
                key, value = None, b""
                for k, _, v in _fields(entry):
                    if k == 1:
                        key = v.decode()
                    elif k == 2:
                        value = v
                out[key] = _feature(value)
    except (IndexError, ValueError, UnicodeDecodeError) as e:
        raise SampleError(f"not a tf.train.Example ({e})") from None
    return out
