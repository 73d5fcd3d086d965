"""The PLS/LMS telegram protocol against the spec's verified vectors (sick_protocol.md §3)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from sensors.pls import (
    ProtocolError,
    TelegramParser,
    change_baud,
    continuous_output,
    crc16,
    decode_measured_values,
    frame,
    parse_telegram,
    request_scan,
    setup_mode,
    stop_output,
)

RECORDED = (
    Path(__file__).resolve().parents[2] / "shared" / "datasets" / "sick" / "lms_scan_361_mm.bin"
)

PUBLISHED = [  # §3.1, every one with a valid CRC
    "02 00 02 00 30 01 31 18",
    "02 00 02 00 20 40 50 08",
    "02 00 02 00 20 41 51 08",
    "02 00 02 00 20 42 52 08",
    "02 00 02 00 20 48 58 08",
    "02 00 02 00 20 24 34 08",
    "02 00 02 00 20 25 35 08",
    "02 00 01 00 31 15 12",
    "02 00 01 00 3A 1E 12",
    "02 00 01 00 74 50 12",
    "02 00 05 00 3B B4 00 32 00 3B 1F",
    "02 00 05 00 3B B4 00 64 00 97 49",
    "02 00 05 00 3B 64 00 19 00 E7 72",
    "02 00 05 00 3B 64 00 64 00 1D 0F",
    "02 00 0A 00 20 00 53 49 43 4B 5F 4C 4D 53 BE C5",
    "02 80 03 00 A0 00 10 16 0A",
    "02 81 03 00 A0 00 10 36 1A",
]
COMPUTED = [  # §3.3
    "02 00 0A 00 20 00 53 49 43 4B 5F 50 4C 53 CC FC",
    "02 00 01 00 10 34 12",
    "02 00 01 00 32 16 12",
    "02 00 06 00 20 27 01 00 69 01 AB D4",
    "02 80 03 00 A0 01 10 14 0B",
    "02 80 02 00 92 10 7F 33",
]
INVALID = "02 00 0A 00 20 00 53 49 43 4B 5F 4C 4D 53 5F B2"  # the published bug: CRC must be BE C5


def hexbytes(text: str) -> bytes:
    return bytes.fromhex(text.replace(" ", ""))


def test_crc_check_values():
    assert crc16(b"123456789") == 0xA656
    assert crc16(b"") == 0


@pytest.mark.parametrize("telegram", PUBLISHED + COMPUTED)
def test_every_vector_of_the_spec_has_a_valid_crc_and_round_trips(telegram):
    raw = hexbytes(telegram)
    assert crc16(raw[:-2]) == int.from_bytes(raw[-2:], "little")
    reply = raw[1] & 0x80
    t = parse_telegram(raw, from_scanner=bool(reply))
    rebuilt = frame(t.command, t.data, t.address, t.status if reply else None)
    assert rebuilt == raw


def test_the_invalid_published_telegram_is_rejected():
    with pytest.raises(ProtocolError, match="bad CRC"):
        parse_telegram(hexbytes(INVALID), from_scanner=False)
    assert crc16(hexbytes(INVALID)[:-2]) == 0xC5BE


def test_command_builders_give_the_published_bytes():
    assert request_scan() == hexbytes("02 00 02 00 30 01 31 18")
    assert continuous_output() == hexbytes("02 00 02 00 20 24 34 08")
    assert stop_output() == hexbytes("02 00 02 00 20 25 35 08")
    assert change_baud(38400) == hexbytes("02 00 02 00 20 40 50 08")
    assert setup_mode() == hexbytes("02 00 0A 00 20 00 53 49 43 4B 5F 50 4C 53 CC FC")
    with pytest.raises(ProtocolError, match="baud"):
        change_baud(1234)


@pytest.mark.skipif(
    not RECORDED.exists(), reason="../shared/datasets/sick is not beside the project"
)
def test_the_recorded_732_byte_scan_decodes():
    raw = RECORDED.read_bytes()
    assert len(raw) == 732
    t = parse_telegram(raw)
    assert (t.command, t.status, len(t.data)) == (0xB0, 0x10, 2 + 2 * 361)
    # this LMS ran with more than 13 distance bits (values up to 9007 mm): 16-bit distances
    values = decode_measured_values(t, distance_bits=16)
    assert values.unit_m == 0.001 and values.ranges.size == 361
    np.testing.assert_allclose(values.ranges[:3], [2.251, 2.251, 2.242])
    assert np.nanmax(values.ranges) == pytest.approx(9.007)
    # the parser finds it in a stream cut anywhere, after garbage and an ACK
    parser = TelegramParser()
    stream = b"\x55\x06" + raw + b"\x02\x80"
    found = [t for k in range(0, len(stream), 37) for t in parser.feed(stream[k : k + 37])]
    assert [f.raw for f in found] == [raw] and parser.acks == 1


def test_synthetic_pls_scan_in_centimetres():
    values = np.full(361, 1000, dtype="<u2")
    values[10] |= 0x2000  # a flag bit
    values[20] = 0x1FFF  # no echo
    raw = frame(0xB0, (0x0169).to_bytes(2, "little") + values.tobytes(), 0x80, 0x10)
    assert raw[:8] == hexbytes("02 80 D6 02 B0 69 01 E8")
    decoded = decode_measured_values(raw)
    assert decoded.unit_m == 0.01 and decoded.ranges[0] == 10.0 and decoded.ranges[10] == 10.0
    assert decoded.flags[10] == 1 and np.isnan(decoded.ranges[20])
    with pytest.raises(ProtocolError, match="not a measured-values"):
        decode_measured_values(hexbytes("02 80 03 00 A0 00 10 16 0A"))


@given(st.binary(max_size=2000))
def test_arbitrary_bytes_never_crash_the_parser_nor_yield_a_bad_frame(data):
    parser = TelegramParser()
    for t in parser.feed(data):
        assert crc16(t.raw[:-2]) == int.from_bytes(t.raw[-2:], "little")


@given(
    st.lists(st.tuples(st.binary(max_size=40), st.integers(0, 3)), max_size=8), st.integers(1, 50)
)
def test_valid_frames_between_garbage_are_all_recovered(pieces, chunk):
    frames = [frame(0xB0, bytes([k]) * (4 + k), 0x80, 0x10) for _, k in pieces]
    stream = b"".join(
        g.replace(b"\x02", b"\x03") + f for (g, _), f in zip(pieces, frames, strict=True)
    )
    parser = TelegramParser()
    found = [
        t.raw for i in range(0, len(stream), chunk) for t in parser.feed(stream[i : i + chunk])
    ]
    assert found == frames


def test_reply_decoders():
    from sensors.pls import (
        decode_errors,
        decode_mode_reply,
        decode_power_on,
        is_not_acknowledged,
        status_level,
    )

    assert decode_mode_reply(hexbytes("02 80 03 00 A0 00 10 16 0A")) is True
    assert decode_mode_reply(hexbytes("02 80 03 00 A0 01 10 14 0B")) is False
    assert is_not_acknowledged(hexbytes("02 80 02 00 92 10 7F 33"))
    errors = frame(0xB2, bytes([0x03, 0x0A, 0x84, 0x01]), 0x80, 0x13)
    assert decode_errors(errors) == [(3, 10, True), (4, 1, False)]
    assert decode_power_on(frame(0x90, b"PLS 101-112 V1.0\x00", 0x80, 0x10)) == "PLS 101-112 V1.0"
    assert [status_level(s) for s in (0x10, 0x12, 0x13, 0x00)] == ["ok", "warning", "error", "ok"]
    with pytest.raises(ProtocolError):
        decode_errors(hexbytes("02 80 03 00 A0 00 10 16 0A"))


def test_a_session_interrupted_by_ctrl_c_keeps_what_was_mapped():
    from features import Pose2, Scan
    from slam.jobs.online import map_live
    from slam.line_slam import SlamConfig, build_line_slam
    from tests.helpers import segment

    def scans():
        for k in range(5):
            phi, r = segment(0.0, 3.0, -30.0, 30.0)
            yield Scan(phi, r, float(k))
        raise KeyboardInterrupt

    slam = build_line_slam(SlamConfig(backend="ekf"), np.zeros(3), Pose2(0, 0, 0))
    result, stats = map_live(scans(), slam)
    assert stats["interrupted"] and stats["scans_received"] == 5 and stats["landmarks"] == 1
    assert result.interrupted and len(result.stamps) == 5 and result.landmarks.shape == (1, 2)
    # the one wall, seen noise-free from a robot that stood still: mapped where it is
    np.testing.assert_allclose(stats["map"], [[0.0, 3.0]], atol=1e-6)
    np.testing.assert_allclose(stats["pose"], [0.0, 0.0, 0.0], atol=1e-6)
