"""Checksums against their published check values and against plain reference loops."""

from functools import reduce
from operator import xor

from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.crc import crc8_dvb_s2, crc16_ccitt, crc32_ieee, ubx_checksum, xor8

CHECK_INPUT = b"123456789"  # the input of every "check" value in the CRC catalogue


def test_crc8_dvb_s2_check_value():
    # reveng CRC catalogue, CRC-8/DVB-S2: width=8 poly=0xd5 init=0x00 check=0xbc
    assert crc8_dvb_s2(CHECK_INPUT) == 0xBC


def test_crc16_ccitt_false_check_value():
    # reveng CRC catalogue, CRC-16/IBM-3740 (CCITT-FALSE): poly=0x1021 init=0xffff check=0x29b1
    assert crc16_ccitt(CHECK_INPUT) == 0x29B1


def test_crc_continuation_equals_whole():
    assert crc8_dvb_s2(b"6789", crc8_dvb_s2(b"12345")) == 0xBC
    assert crc16_ccitt(b"6789", crc16_ccitt(b"12345")) == 0x29B1


def test_ubx_checksum_known_frames():
    # u-blox frames with their transmitted CK_A, CK_B (sensors.md §3.5)
    mon_ver_poll = bytes.fromhex("0a040000")
    assert ubx_checksum(mon_ver_poll) == (0x0E, 0x34)
    cfg_rate_200ms = bytes.fromhex("0608 0600 c800 0100 0100")
    assert ubx_checksum(cfg_rate_200ms) == (0xDE, 0x6A)
    ack_ack_cfg_prt = bytes.fromhex("0501 0200 0600")
    assert ubx_checksum(ack_ack_cfg_prt) == (0x0E, 0x37)


def test_xor8_known_sentences():
    # u-blox M8 receiver description example sentence; its checksum is *5B
    gga = b"GPGGA,092725.00,4717.11399,N,00833.91590,E,1,08,1.01,499.6,M,48.0,M,,"
    assert xor8(gga) == 0x5B
    # MSP v1 MSP_API_VERSION request 24 4d 3c 00 01 01: XOR over size and command
    assert xor8(bytes([0x00, 0x01])) == 0x01
    assert xor8(b"") == 0


def _fletcher_loop(data):
    a = b = 0
    for byte in data:
        a = (a + byte) & 0xFF
        b = (b + a) & 0xFF
    return a, b


def _crc8_bitwise(data, poly=0xD5):
    crc = 0
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def _crc16_bitwise(data):
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=2000))
def test_fast_forms_equal_reference_loops(data):
    assert ubx_checksum(data) == _fletcher_loop(data)
    assert xor8(data) == reduce(xor, data, 0)
    assert crc8_dvb_s2(data) == _crc8_bitwise(data)
    assert crc16_ccitt(data) == _crc16_bitwise(data)


def test_crc32_ieee_check_value():
    # reveng CRC catalogue, CRC-32/ISO-HDLC (the 802.11 FCS): check=0xcbf43926
    assert crc32_ieee(CHECK_INPUT) == 0xCBF43926
