"""Hypothesis fuzz of the stream and ASCII parsers (the long run is `python tests/ins/fuzz_vn300.py N`)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st


def _load_fuzz_module():  # the fuzz script lives beside this file; load it whatever pytest's import mode
    spec = importlib.util.spec_from_file_location("fuzz_vn300", Path(__file__).with_name("fuzz_vn300.py"))
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_fuzz = _load_fuzz_module()
check_line, check_stream = _fuzz.check_line, _fuzz.check_stream
random_input, random_packet = _fuzz.random_input, _fuzz.random_packet

_POOL = [random_packet(np.random.default_rng(s)) for s in range(16)]
_chunk = st.one_of(
    st.binary(max_size=40),
    st.sampled_from(_POOL),
    st.sampled_from(_POOL).flatmap(lambda p: st.integers(1, len(p) - 1).map(lambda k: p[:k])),
    st.binary(max_size=10).map(lambda b: b"\xfa" + b),
    st.text(alphabet=st.characters(min_codepoint=0x20, max_codepoint=0x7E), max_size=30).map(
        lambda t: b"$" + t.encode() + b"\r\n"
    ),
)


@settings(max_examples=300, deadline=None)
@given(chunks=st.lists(_chunk, max_size=8), cuts=st.lists(st.integers(0, 400), max_size=4))
def test_stream_never_raises_and_accounts_for_every_byte(chunks: list[bytes], cuts: list[int]) -> None:
    data = b"".join(chunks)
    stats = check_stream(data, [min(c, len(data)) for c in cuts])
    whole = sum(1 for c in chunks if c in _POOL)
    # Valid packets are never lost unless random bytes before them form a false candidate (rare):
    assert stats.packets >= whole or stats.crc_errors + stats.unsupported + stats.truncated > 0


@settings(max_examples=300, deadline=None)
@given(line=st.binary(max_size=80))
def test_ascii_parser_only_raises_its_error(line: bytes) -> None:
    check_line(line)
    check_line(b"$" + line)


def test_numpy_generated_inputs() -> None:
    rng = np.random.default_rng(7)
    for _ in range(300):
        check_stream(*random_input(rng, _POOL))
