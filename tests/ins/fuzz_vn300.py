"""Fuzz the VN-300 stream parser and the ASCII parser: `python tests/ins/fuzz_vn300.py N [SEED]`.

Each input is a random mix of valid packets, corrupted/truncated packets, stray sync bytes, text lines and
random bytes, fed in random pieces. Checked for every input: no exception escapes the stream parser; every
byte is accounted for exactly once (packet, text line or skipped); every packet returned has a zero CRC
residual, sits at its offset and decodes the same standalone. `parse_ascii` may only raise Vn300AsciiError.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from services.ins.vn300_ascii import AsciiMessage, Vn300AsciiError, build_ascii, parse_ascii
from services.ins.vn300_binary import Vn300Packet, Vn300Parser, Vn300Stats, decode_packet
from services.ins.vn300_encode import encode_packet
from services.ins.vn300_fields import FIELD_BY_KEY, crc16_xmodem


def check_stream(data: bytes, cuts: list[int]) -> Vn300Stats:
    """Feed `data` split at `cuts`, flush, and check the invariants; AssertionError on a violation."""
    parser = Vn300Parser()
    out: list[Vn300Packet | AsciiMessage] = []
    prev = 0
    for c in [*sorted(cuts), len(data)]:
        out += parser.feed(data[prev:c])
        prev = c
    out += parser.flush()
    accounted = parser.stats.skipped_bytes
    end = 0
    for item in out:
        assert item.offset >= end, "items overlap or are out of order"
        if isinstance(item, Vn300Packet):
            assert data[item.offset : item.offset + len(item.raw)] == item.raw
            assert crc16_xmodem(item.raw[1:]) == 0
            assert repr(decode_packet(item.raw).fields) == repr(item.fields)  # NaN-safe
            size = len(item.raw)
        else:
            size = item.length
        accounted += size
        end = item.offset + size
    assert accounted == len(data), f"{accounted} bytes accounted for, {len(data)} fed"
    assert parser.pending == 0
    return parser.stats


def check_line(line: bytes) -> None:
    try:
        parse_ascii(line)
    except Vn300AsciiError:
        pass


_FMT_RANGES = {"B": (0, 2**8), "b": (-(2**7), 2**7), "H": (0, 2**16), "h": (-(2**15), 2**15)}
_FMT_RANGES |= {"I": (0, 2**32), "Q": (0, 2**63)}


def _values(rng: np.random.Generator, fmt: str) -> tuple:
    out: list = []
    for ch in fmt:
        if ch in "fd":
            out.append(float(rng.normal(0.0, 1e3)))
        else:
            lo, hi = _FMT_RANGES[ch]
            out.append(int(rng.integers(lo, hi)))
    return tuple(out)


def _expand(fmt: str) -> str:
    out, count = [], ""
    for ch in fmt:
        if ch.isdigit():
            count += ch
        else:
            out.append(ch * int(count or 1))
            count = ""
    return "".join(out)


def random_packet(rng: np.random.Generator) -> bytes:
    keys = list(FIELD_BY_KEY)
    fields: dict = {}
    for i in rng.choice(len(keys), size=int(rng.integers(1, 6)), replace=False):
        spec = FIELD_BY_KEY[keys[int(i)]]
        if spec.var is None:
            vals = _values(rng, _expand(spec.fmt))
            fields[spec.key] = vals[0] if len(vals) == 1 else vals
        else:
            items = tuple(_values(rng, spec.var.item_fmt) for _ in range(int(rng.integers(0, 4))))
            fields[spec.key] = items if spec.name == "sat_info" else (float(rng.normal()), 2300, items)
    return encode_packet(fields)


def random_input(rng: np.random.Generator, pool: list[bytes]) -> tuple[bytes, list[int]]:
    pieces: list[bytes] = []
    for _ in range(int(rng.integers(1, 7))):
        kind = int(rng.integers(0, 7))
        if kind == 0:
            pieces.append(rng.bytes(int(rng.integers(0, 48))))
        elif kind == 1:
            pieces.append(pool[int(rng.integers(len(pool)))])
        elif kind == 2:  # corrupted packet
            p = bytearray(pool[int(rng.integers(len(pool)))])
            p[int(rng.integers(len(p)))] ^= 1 << int(rng.integers(8))
            pieces.append(bytes(p))
        elif kind == 3:  # truncated packet
            p = pool[int(rng.integers(len(pool)))]
            pieces.append(p[: int(rng.integers(1, len(p)))])
        elif kind == 4:  # stray sync + random header
            pieces.append(b"\xfa" + rng.bytes(int(rng.integers(0, 12))))
        elif kind == 5:
            pieces.append(build_ascii("VNYMR", [f"{v:.3f}" for v in rng.normal(size=int(rng.integers(0, 5)))]))
        else:  # '$' then random printable or random bytes
            body = rng.integers(0x20, 0x7F, size=int(rng.integers(0, 30)), dtype=np.uint8).tobytes()
            pieces.append(b"$" + body + (b"\r\n" if rng.random() < 0.5 else rng.bytes(2)))
    data = b"".join(pieces)
    cuts = [int(c) for c in rng.integers(0, len(data) + 1, size=int(rng.integers(0, 4)))]
    return data, cuts


def run(n: int, seed: int = 0) -> dict[str, int]:
    rng = np.random.default_rng(seed)
    pool = [random_packet(rng) for _ in range(64)]
    totals = Vn300Stats()
    for _ in range(n):
        data, cuts = random_input(rng, pool)
        st = check_stream(data, cuts)
        for k, v in st.as_dict().items():
            setattr(totals, k, getattr(totals, k) + v)
        check_line(data[: int(rng.integers(0, 80))])
    return totals.as_dict()


def main(argv: list[str]) -> int:
    n = int(argv[1]) if len(argv) > 1 else 10_000
    seed = int(argv[2]) if len(argv) > 2 else 0
    t0 = time.perf_counter()
    totals = run(n, seed)
    print(f"{n} inputs, seed {seed}, {time.perf_counter() - t0:.1f} s, no failure; totals {totals}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
