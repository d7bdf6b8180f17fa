#!/usr/bin/env python3
"""Writes a small valid blob from docs/blob-format.md alone (no Rust code):
the fuzz seed quant/fuzz/seeds/small.srb, and a check that the format page
is enough to write a blob in another language (quant's tests parse it).

    python3 quant/fuzz/make_seed.py quant/fuzz/seeds/small.srb
"""
import binascii
import struct
import sys

def pad(n, to):
    return (n + to - 1) // to * to

def blob(config: bytes, tensors):
    """tensors: (name, dtype code, shape, data bytes, scales or None)."""
    table = b""
    payload = b""
    entries = []
    for name, dtype, shape, data, scales in tensors:
        data_off = len(payload)
        payload += data + b"\0" * (pad(len(data), 64) - len(data))
        scale_off, scale_count = 0, 0
        if scales is not None:
            scale_off, scale_count = len(payload), len(scales)
            s = struct.pack("<%df" % len(scales), *scales)
            payload += s + b"\0" * (pad(len(s), 64) - len(s))
        dims = list(shape) + [0] * (6 - len(shape))
        e = struct.pack("<HBBB3xQQQII6I", len(name), dtype, len(shape), 1 if dtype == 2 else 0,
                        data_off, len(data), scale_off, scale_count, 0, *dims) + name
        e += b"\0" * (pad(len(e), 8) - len(e))
        entries.append(e)
    table = b"".join(entries)
    header_bytes = pad(64 + len(config), 8) + len(table)
    payload_offset = pad(header_bytes, 64)
    head = struct.pack("<8sIIIIQQII", b"SRDBLOB\0", 1, 0x01020304, header_bytes, len(tensors),
                       payload_offset, len(payload), len(config), 0)
    head += b"\0" * (64 - len(head))
    body = config + b"\0" * (pad(64 + len(config), 8) - 64 - len(config)) + table
    body += b"\0" * (payload_offset - 64 - len(body))
    data = bytearray(head + body + payload)
    crc = binascii.crc32(bytes(data[:48]) + b"\0" * 4 + bytes(data[52:]))
    data[48:52] = struct.pack("<I", crc)
    return bytes(data)

if __name__ == "__main__":
    f32 = struct.pack("<6f", 1.0, -2.0, 0.5, 3.25, -0.125, 8.0)
    f16 = struct.pack("<4e", 1.0, -1.5, 0.25, 65504.0)
    i8 = struct.pack("<6b", 1, -127, 127, 0, 5, -5)
    out = blob(b'{"seed": true}', [
        (b"a.weight", 0, (2, 3), f32, None),
        (b"b.weight", 1, (4,), f16, None),
        (b"c.weight", 2, (2, 3), i8, [0.5, 0.25]),
    ])
    with open(sys.argv[1], "wb") as fh:
        fh.write(out)
    print(f"wrote {sys.argv[1]}: {len(out)} bytes")
