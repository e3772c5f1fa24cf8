"""A bounded run of the CAN fuzzer (tests/gateway/fuzz_can.py; the 1,000,000-frame run is done by hand)."""

from tests.gateway.fuzz_can import run


def test_fuzzed_frames_never_crash_and_are_all_counted() -> None:
    c = run(5000, seed=11)
    assert c["frames"] == 5000
    assert c["decoded"] > 500 and c["unknown_id"] > 100 and c["wrong_dlc"] > 50 and c["checksum"] > 50
