"""Hostile upload files, built in the tests (issue 19 part 4): each with the answer it must get.

Small items are bytes; big ones (50 MB of NMEA garbage, 10^6 CSV rows) are seeded generators
of 1 MiB chunks, so neither the test nor anything else needs to hold them whole. The MP4
crafting edits a real file made by ml.sim.synthetic_video: box sizes are rewritten where a
box grows, and moov stays after mdat so no chunk offset moves.
"""

import contextlib
import hashlib
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

MIB = 1 << 20
# Each expected answer is (status, code) as the upload path documents them: 400 for a
# malformed request, 413 for a size over a limit, 415 for the wrong kind of file, 422 for a
# file of the right kind whose content is refused (ml.video / ml.gps error codes).
Answer = tuple[int, str]


@dataclass(frozen=True)
class Item:
    name: str
    kind: str  # the upload's metadata kind: video | gps
    expected: frozenset[Answer]
    data: bytes = b""
    chunks: Callable[[], Iterator[bytes]] | None = None  # big items: regenerated per pass
    size_bytes: int = 0  # of `chunks`

    def body(self) -> Iterator[bytes]:
        if self.chunks is None:
            yield self.data
        else:
            yield from self.chunks()

    @property
    def length(self) -> int:
        return self.size_bytes if self.chunks is not None else len(self.data)

    def sha256(self) -> str:
        digest = hashlib.sha256()
        for chunk in self.body():
            digest.update(chunk)
        return digest.hexdigest()


def expect(*answers: Answer) -> frozenset[Answer]:
    return frozenset(answers)


# --------------------------------------------------------------------------- MP4 boxes


def iter_boxes(buf: bytes, start: int, end: int) -> Iterator[tuple[bytes, int, int, int]]:
    """(type, offset, header bytes, size) of the boxes in buf[start:end]."""
    pos = start
    while pos + 8 <= end:
        size, box_type = struct.unpack(">I4s", buf[pos : pos + 8])
        header = 8
        if size == 1:
            size = struct.unpack(">Q", buf[pos + 8 : pos + 16])[0]
            header = 16
        elif size == 0:
            size = end - pos
        yield box_type, pos, header, size
        pos += size


def find_box(buf: bytes, path: list[bytes], start: int = 0, end: int | None = None) -> int:
    """Offset of the box at `path` (e.g. moov/trak/mdia/mdhd)."""
    end = len(buf) if end is None else end
    for box_type, pos, header, size in iter_boxes(buf, start, end):
        if box_type == path[0]:
            return pos if len(path) == 1 else find_box(buf, path[1:], pos + header, pos + size)
    raise KeyError(b"/".join(path))


TRAK = [b"moov", b"trak"]
STBL = [*TRAK, b"mdia", b"minf", b"stbl"]
AVCC = [*STBL, b"stsd", b"avc1", b"avcC"]
# Bytes between a box's header and its first child, for the sample-description boxes.
_CHILDREN_AFTER = {b"stsd": 8, b"avc1": 78}


def claim_duration(mp4: bytes, duration_s: int) -> bytes:
    """The same frames, every header saying `duration_s`: mvhd, tkhd, mdhd, elst and the one
    stts entry (FFmpeg trusts the sample table over mdhd, so the frames are spread out)."""
    buf = bytearray(mp4)
    mvhd = find_box(buf, [b"moov", b"mvhd"])
    assert buf[mvhd + 8] == 0, "version 0 (32-bit) mvhd"
    movie_scale = struct.unpack(">I", buf[mvhd + 20 : mvhd + 24])[0]
    struct.pack_into(">I", buf, mvhd + 24, duration_s * movie_scale)
    struct.pack_into(">I", buf, find_box(buf, [*TRAK, b"tkhd"]) + 28, duration_s * movie_scale)
    mdhd = find_box(buf, [*TRAK, b"mdia", b"mdhd"])
    media_scale = struct.unpack(">I", buf[mdhd + 20 : mdhd + 24])[0]
    struct.pack_into(">I", buf, mdhd + 24, duration_s * media_scale)
    stts = find_box(buf, [*STBL, b"stts"])
    entries, frames = struct.unpack(">II", buf[stts + 12 : stts + 20])
    assert entries == 1, "one constant frame duration"
    struct.pack_into(">I", buf, stts + 20, duration_s * media_scale // frames)
    with contextlib.suppress(KeyError):  # no edit list: nothing else to change
        elst = find_box(buf, [*TRAK, b"edts", b"elst"])
        struct.pack_into(">I", buf, elst + 16, duration_s * movie_scale)
    return bytes(buf)


class _Bits:
    """An H.264 RBSP read bit by bit (exp-Golomb ue(v) included)."""

    def __init__(self, data: bytes) -> None:
        self.bits = "".join(f"{b:08b}" for b in data)
        self.pos = 0

    def u(self, n: int) -> int:
        value = int(self.bits[self.pos : self.pos + n], 2) if n else 0
        self.pos += n
        return value

    def ue(self) -> int:
        zeros = 0
        while self.bits[self.pos] == "0":
            zeros += 1
            self.pos += 1
        return self.u(zeros + 1) - 1


def _ue_bits(value: int) -> str:
    binary = f"{value + 1:b}"
    return "0" * (len(binary) - 1) + binary


def _unescape(nal: bytes) -> bytes:
    out, zeros = bytearray(), 0
    for byte in nal:
        if zeros >= 2 and byte == 3:
            zeros = 0
            continue
        out.append(byte)
        zeros = zeros + 1 if byte == 0 else 0
    return bytes(out)


def _escape(rbsp: bytes) -> bytes:
    out, zeros = bytearray(), 0
    for byte in rbsp:
        if zeros >= 2 and byte <= 3:
            out.append(3)
            zeros = 0
        out.append(byte)
        zeros = zeros + 1 if byte == 0 else 0
    return bytes(out)


_HIGH_PROFILES = {100, 110, 122, 244, 44, 83, 86, 118, 128, 138, 139, 134, 135}


def sps_with_size(sps: bytes, width_mbs: int, height_mbs: int) -> bytes:
    """An H.264 SPS NAL unit with its picture size replaced (in 16-pixel macroblocks)."""
    bits = _Bits(_unescape(sps[1:]))
    profile = bits.u(8)
    bits.u(16)  # constraint flags, level
    bits.ue()  # seq_parameter_set_id
    if profile in _HIGH_PROFILES:
        if bits.ue() == 3:  # chroma_format_idc
            bits.u(1)
        bits.ue()
        bits.ue()
        bits.u(1)
        assert bits.u(1) == 0, "no scaling matrices (x264's default)"
    bits.ue()  # log2_max_frame_num_minus4
    poc_type = bits.ue()
    assert poc_type in (0, 2), "x264 writes POC type 0 or 2"
    if poc_type == 0:
        bits.ue()
    bits.ue()  # max_num_ref_frames
    bits.u(1)
    head = bits.bits[: bits.pos]
    bits.ue()
    bits.ue()
    tail = bits.bits[bits.pos :].rstrip("0")[:-1]  # without the stop bit and its padding
    out = head + _ue_bits(width_mbs - 1) + _ue_bits(height_mbs - 1) + tail + "1"
    out += "0" * (-len(out) % 8)
    return sps[:1] + _escape(int(out, 2).to_bytes(len(out) // 8, "big"))


def _rebuild(
    buf: bytes, start: int, end: int, path: list[bytes], edit: Callable[[bytes], bytes]
) -> bytes:
    out = bytearray()
    for box_type, pos, header, size in iter_boxes(buf, start, end):
        box = buf[pos : pos + size]
        if path and box_type == path[0]:
            if len(path) == 1:
                box = edit(box)
            else:
                assert header == 8
                skip = _CHILDREN_AFTER.get(box_type, 0)
                inner = _rebuild(buf, pos + 8 + skip, pos + size, path[1:], edit)
                payload = box[8 : 8 + skip] + inner
                box = struct.pack(">I4s", 8 + len(payload), box_type) + payload
        out += box
    return bytes(out)


def claim_frame_size(mp4: bytes, width_px: int, height_px: int) -> bytes:
    """The same file, its avcC sequence parameter set declaring width_px x height_px."""
    order = [box_type for box_type, *_ in iter_boxes(mp4, 0, len(mp4))]
    assert order.index(b"mdat") < order.index(b"moov"), "moov after mdat: no offset moves"

    def edit(avcc: bytes) -> bytes:
        body = avcc[8:]
        assert body[5] & 0x1F == 1, "one SPS"
        n = struct.unpack(">H", body[6:8])[0]
        sps = sps_with_size(body[8 : 8 + n], -(-width_px // 16), -(-height_px // 16))
        body = body[:6] + struct.pack(">H", len(sps)) + sps + body[8 + n :]
        return struct.pack(">I4s", 8 + len(body), b"avcC") + body

    return _rebuild(mp4, 0, len(mp4), AVCC, edit)


def without_moov(mp4: bytes) -> bytes:
    """A recording never finalised: everything up to the moov box (written last)."""
    return mp4[: find_box(mp4, [b"moov"])]


def mdat_cut(mp4: bytes) -> bytes:
    """A faststart file (moov first) cut in the middle of its mdat."""
    mdat = find_box(mp4, [b"mdat"])
    assert find_box(mp4, [b"moov"]) < mdat, "faststart"
    return mp4[: (mdat + len(mp4)) // 2]


# --------------------------------------------------------------------------- GPS


CSV_HEAD = "t_s,lat,lon\n"
T0_S = 1_780_000_000


def csv_rows(*rows: str) -> bytes:
    return (CSV_HEAD + "".join(r + "\n" for r in rows)).encode()


def gpx(body: str, doctype: str = "") -> bytes:
    return (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        + doctype
        + '<gpx version="1.1" creator="hostile" xmlns="http://www.topografix.com/GPX/1/1">'
        + "<trk><name>"
        + body
        + "</name><trkseg>"
        + '<trkpt lat="60.1" lon="24.9"><time>2026-06-01T08:00:00Z</time></trkpt>'
        + '<trkpt lat="60.1001" lon="24.9"><time>2026-06-01T08:00:01Z</time></trkpt>'
        + "</trkseg></trk></gpx>\n"
    ).encode()


def entity_bomb() -> bytes:
    """A billion laughs: ten levels of ten references each, 10^10 'lol's if expanded."""
    levels = ['<!ENTITY l0 "lol">'] + [
        f'<!ENTITY l{i} "{f"&l{i - 1};" * 10}">' for i in range(1, 10)
    ]
    return gpx("&l9;", "<!DOCTYPE gpx [" + "".join(levels) + "]>\n")


def external_entity(target: str) -> bytes:
    return gpx("&xxe;", f'<!DOCTYPE gpx [<!ENTITY xxe SYSTEM "file://{target}">]>\n')


def external_dtd(target: str) -> bytes:
    return gpx("walk", f'<!DOCTYPE gpx SYSTEM "file://{target}">\n')


def garbage_nmea(total_bytes: int, seed: int) -> Callable[[], Iterator[bytes]]:
    """NMEA-looking noise: '$', talker letters, commas, digits, '*' and newlines at random,
    after one real-looking RMC line so the sniffer takes it for NMEA."""
    alphabet = np.frombuffer(b"$GPRMCGNGGA,,,.*0123456789ABCDEFNSWE\r\n", dtype=np.uint8)
    first = b"$GPRMC,080000.00,A,6010.000,N,02454.000,E,0.0,0.0,010626,,,A*00\n"

    def chunks() -> Iterator[bytes]:
        rng = np.random.default_rng(seed)
        yield first
        left = total_bytes - len(first)
        while left:
            n = min(left, MIB)
            yield alphabet[rng.integers(0, alphabet.size, n)].tobytes()
            left -= n

    return chunks


def identical_rows(rows: int) -> tuple[Callable[[], Iterator[bytes]], int]:
    row = f"{T0_S},60.1,24.9\n".encode()
    per_chunk = MIB // len(row)

    def chunks() -> Iterator[bytes]:
        yield CSV_HEAD.encode()
        left = rows
        while left:
            n = min(left, per_chunk)
            yield row * n
            left -= n

    return chunks, len(CSV_HEAD) + rows * len(row)
