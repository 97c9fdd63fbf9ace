#!/usr/bin/env python3
"""Write small seed inputs for the fuzz targets: a 2-page 8×6 u16 TIFF (little- and big-endian) and raw
frame bodies. The f32 seed is calib/demo/psf_focus_1.tif (copied by run.sh)."""
import os
import struct
import sys

out = sys.argv[1] if len(sys.argv) > 1 else "corpus"


def tiff_u16(w, h, pages, endian):
    e = "<" if endian == "II" else ">"
    data = bytearray(endian.encode() + struct.pack(e + "HI", 42, 8))
    entries_per_ifd = 8
    ifd_size = 2 + 12 * entries_per_ifd + 4
    off = 8
    for p in range(pages):
        pix = struct.pack(e + "%dH" % (w * h), *[(p * 997 + i * 31) % 65536 for i in range(w * h)])
        strip_off = off + ifd_size
        nxt = strip_off + len(pix) if p + 1 < pages else 0
        tags = [(256, 3, 1, w), (257, 3, 1, h), (258, 3, 1, 16), (259, 3, 1, 1), (262, 3, 1, 1),
                (273, 4, 1, strip_off), (278, 3, 1, h), (279, 4, 1, len(pix))]
        ifd = struct.pack(e + "H", len(tags))
        for tag, typ, cnt, val in tags:
            if typ == 3:
                ifd += struct.pack(e + "HHIHH", tag, typ, cnt, val, 0)
            else:
                ifd += struct.pack(e + "HHII", tag, typ, cnt, val)
        ifd += struct.pack(e + "I", nxt)
        data += ifd + pix
        off = len(data)
    return bytes(data)


os.makedirs(os.path.join(out, "tiff_frames"), exist_ok=True)
os.makedirs(os.path.join(out, "raw_frames"), exist_ok=True)
with open(os.path.join(out, "tiff_frames", "u16_le_2p.tif"), "wb") as f:
    f.write(tiff_u16(8, 6, 2, "II"))
with open(os.path.join(out, "tiff_frames", "u16_be_1p.tif"), "wb") as f:
    f.write(tiff_u16(5, 3, 1, "MM"))
# raw: selectors (w, h, count, query kinds) then 2 frames of 4×3 u16.
with open(os.path.join(out, "raw_frames", "two_4x3.bin"), "wb") as f:
    f.write(bytes([4, 3, 2, 6, 6, 6]) + bytes(range(48)))
with open(os.path.join(out, "raw_frames", "no_count.bin"), "wb") as f:
    f.write(bytes([2, 2, 0, 7, 7, 0]) + bytes(8))
