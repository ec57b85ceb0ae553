"""Record and replay (issue 4 §4): the passive decode of a recorded log gives exactly the
measurements the live drivers produced; a rerun reproduces the drivers' outputs and reports
the first divergence of a log whose firmware writes differ; a truncated log decodes and
reruns up to its last complete event; raw GNSS captures decode; the CLI's error paths."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pytest
from pynmeagps import NMEAReader
from pyubx2 import UBX_PROTOCOL, UBXReader

from firmware_ref.drivers.ist8310 import body_from_chip, counts_to_q16
from firmware_ref.params import Params
from protocol import ubx
from sim_bridge import cli
from sim_bridge.devices.ms5611 import prom_crc4
from sim_bridge.logs.cqlog import BaudEvent, I2cEvent, LogWriter, UartEvent, read_log
from sim_bridge.logs.decode import (
    GnssDecoder,
    Ist8310Decoder,
    LogDecoder,
    Ms5611Decoder,
    decode_gps_raw,
    format_record,
)
from sim_bridge.logs.rerun import rerun
from sim_bridge.runs.record import SCENARIOS, record

DATA = Path(__file__).resolve().parents[2] / "data"
SECONDS = 8.0
SEED = 5
DROPOUT_US = (6_000_000, 6_600_000)  # a GNSS dropout inside the faulted recording


class Publications:
    """Every new measurement of each driver, read after each tick (the firmware copies a
    measurement when its ``seq`` changed)."""

    def __init__(self) -> None:
        self.baro: list[tuple] = []
        self.mag: list[tuple] = []
        self.gnss: list[tuple] = []
        self._seq = (0, 0, 0)

    def __call__(self, t: int, d) -> None:
        b, c, g = d.baro, d.compass, d.gnss
        if b.seq != self._seq[0]:
            assert b.seq == self._seq[0] + 1, "one baro measurement per tick at most"
            self.baro.append((b.t_us, b.pressure_pa, b.temperature_centi_c, b.z))
        if c.seq != self._seq[1]:
            assert c.seq == self._seq[1] + 1
            self.mag.append((c.t_us, c.raw, c.mag))
        if g.seq != self._seq[2]:
            assert g.seq == self._seq[2] + 1
            ned = (g.gnss_n, g.gnss_e, g.gnss_d, g.gnss_vn, g.gnss_ve, g.gnss_vd)
            self.gnss.append((t, g.gnss_ok, g.fix, g.fix_us, ned))
        self._seq = (b.seq, c.seq, g.seq)


def _faults(t: int, rig) -> None:
    """Bus errors and a GNSS dropout, so the log has failed transactions and lost fixes."""
    if t == 3_000_000:
        rig.i2c.nack_next(4)
    elif t == 4_000_000:
        rig.i2c.stick(4_030_000)
    elif t == 5_000_000:
        rig.receiver.drop_out(*DROPOUT_US)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """An 8 s survey with noise and faults: the log, the live run, its publications."""
    path = tmp_path_factory.mktemp("replay") / "survey.cqlog"
    pubs = Publications()
    live = record(
        path,
        scenario="survey",
        seconds=SECONDS,
        seed=SEED,
        observe=pubs,
        keep_snapshots=True,
        before_tick=_faults,
    )
    return path, live, pubs


@pytest.fixture(scope="module")
def decoded(recorded):
    path, _, _ = recorded
    decoder = LogDecoder(path)
    return decoder, list(decoder)


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines(keepends=True)


def _write(path: Path, lines: list[str]) -> Path:
    path.write_text("".join(lines))
    return path


# -- passive decode: bit for bit -------------------------------------------------------------


def test_recording_has_every_kind_of_traffic(recorded):
    path, live, _ = recorded
    log = read_log(path)
    assert log.end is not None and log.end.t == live.end_us == 7_999_000
    assert len(log.events) == live.events
    assert log.header["info"] == {
        "scenario": "survey",
        "seconds": SECONDS,
        "seed": SEED,
        "noise": True,
        "tick_us": 1000,
        "start_us": 0,
    }
    assert Params(log.header["params"]) == Params()
    errors = {e.err for e in log.events if isinstance(e, I2cEvent) and e.err}
    assert errors == {"nack", "stuck"}
    d = live.drivers
    assert d.gnss.stats["fix_lost"] >= 1 and d.gnss.configured
    assert (d.baro.health.name, d.compass.health.name, d.gnss.health.name) == ("OK",) * 3


def test_decoded_baro_is_exactly_what_the_driver_published(recorded, decoded):
    _, live, pubs = recorded
    _, records = decoded
    baro = [r for r in records if r["sensor"] == "ms5611"]
    ground = [r for r in baro if r["status"] == "ground"]
    published = [r for r in baro if r["status"] == "ok"]
    # The driver averages its first baro.ground_samples pressures without publishing them;
    # the last of them is the first one published.
    assert len(ground) == Params()["baro.ground_samples"] - 1
    assert ground[-1]["t"] < published[0]["t"]
    assert len(published) == len(pubs.baro) == live.drivers.baro.seq > 500
    assert [
        (r["t"], r["pressure_pa"], r["temperature_centi_c"], -int(r["altitude_m"] * 65536))
        for r in published
    ] == pubs.baro
    assert all(r["temperature_c"] == r["temperature_centi_c"] / 100 for r in baro)
    assert len(baro) == len(ground) + len(published)  # nothing implausible


def test_decoded_field_is_exactly_what_the_driver_published(recorded, decoded):
    _, live, pubs = recorded
    _, records = decoded
    mag = [r for r in records if r["sensor"] == "ist8310"]
    assert all(r["status"] == "ok" and r["res16"] is False for r in mag)
    assert len(mag) == len(pubs.mag) == live.drivers.compass.seq > 700
    assert [(r["t"], tuple(r["raw"])) for r in mag] == [(t, raw) for t, raw, _ in pubs.mag]
    axes = live.drivers.compass.axes
    for r, (_, raw, q16) in zip(mag, pubs.mag, strict=True):
        assert r["field_ut"] == [c * 3 / 10 for c in raw]  # 0.3 µT/LSB (datasheet)
        assert q16 == body_from_chip(counts_to_q16(raw), axes)  # no calibration by default
        assert all(abs(u * 65536 - q) <= 0.5 for u, q in zip(r["body_ut"], q16, strict=True))
        assert r["body_ut"] == [r["field_ut"][0], r["field_ut"][1], -r["field_ut"][2]]


def test_decoded_fixes_are_exactly_what_the_driver_published(recorded, decoded):
    _, live, pubs = recorded
    _, records = decoded
    fixes = [r for r in records if r["sensor"] == "neo_m8"]
    assert {r["msg"] for r in fixes} == {"NAV-PVT"}
    usable = [r for r in fixes if r["usable"]]
    got = [p for p in pubs.gnss if p[1] == 1]
    assert len(usable) == len(got) > 40
    assert [
        (
            r["t"],
            r["lat_e7"],
            r["lon_e7"],
            r["height_msl_mm"],
            r["vel_n_mm_s"],
            r["vel_e_mm_s"],
            r["vel_d_mm_s"],
            tuple(int(v * 65536) for v in r["ned_m"] + r["vel_ned_m_s"]),
        )
        for r in usable
    ] == [
        (t, f.lat_e7, f.lon_e7, f.height_msl_mm, f.vel_n_mm_s, f.vel_e_mm_s, f.vel_d_mm_s, ned)
        for t, _, f, _, ned in got
    ]
    assert all(fix_us == t for t, _, _, fix_us, _ in got)  # a fix is published when received
    # Lost fixes: before the first fix and in the dropout, each an unusable NAV-PVT.
    lost = [p for p in pubs.gnss if p[1] == 0]
    assert len(lost) == live.drivers.gnss.stats["fix_lost"] >= 1
    unusable_t = {r["t"] for r in fixes if not r["usable"]}
    assert all(t in unusable_t and DROPOUT_US[0] <= t <= DROPOUT_US[1] + 200_000 for t, *_ in lost)


def test_decoded_nav_pvt_agrees_with_pyubx2_on_the_logged_bytes(recorded, decoded):
    path, _, _ = recorded
    _, records = decoded
    log = read_log(path)
    rx = b"".join(
        e.data for e in log.events if getattr(e, "dir", None) == "rx" and e.t > 100_000
    )  # after the baud handshake: UBX only
    theirs = [
        m
        for _, m in UBXReader(io.BytesIO(rx), protfilter=UBX_PROTOCOL, quitonerror=0)
        if m is not None and m.identity == "NAV-PVT"
    ]
    ours = [r for r in records if r.get("msg") == "NAV-PVT" and r["t"] > 100_000]
    assert len(ours) == len(theirs) > 40
    for r, m in zip(ours, theirs, strict=True):
        assert (r["lat_e7"], r["lon_e7"]) == (round(m.lat * 1e7), round(m.lon * 1e7))
        assert (r["height_msl_mm"], r["num_sv"], r["fix_type"]) == (m.hMSL, m.numSV, m.fixType)
        assert (r["vel_n_mm_s"], r["vel_e_mm_s"], r["vel_d_mm_s"]) == (m.velN, m.velE, m.velD)


def test_decode_summary_counts_errors_and_configuration(decoded):
    decoder, records = decoded
    lines = decoder.summary()
    assert lines[0].startswith(f"{len(records)} measurements from ")
    assert "log complete" in lines[0]
    baro = decoder.decoders[("i2c", 0, 0x77)].stats
    mag = decoder.decoders[("i2c", 0, 0x0E)].stats
    gnss = decoder.decoders[("uart", "gps")].stats
    assert baro["nack"] + mag["nack"] == 4
    assert baro["stuck"] + mag["stuck"] >= 2
    assert baro["prom_reads"] >= 1 and baro["prom_crc"] == 0
    assert gnss["tx:CFG-RATE"] == 1 and gnss["tx:CFG-NAV5"] == 1 and gnss["tx:CFG-PRT"] >= 2
    assert gnss["rx:ACK-ACK"] >= 10 and gnss["baud_changes"] >= 1
    assert any(line.startswith("ms5611 (i2c0:0x77): PROM ok") for line in lines)


# -- passive decode of other firmware's traffic ------------------------------------------------

DATASHEET_C = (40127, 36924, 23317, 23282, 33464, 28312)  # MS5611 datasheet example


def _i2c(t: int, addr: int, wr: str, rd: str = "", err: str | None = None) -> I2cEvent:
    return I2cEvent(t, 0, addr, bytes.fromhex(wr), bytes.fromhex(rd), err, 0 if err else -1)


def test_ms5611_decoder_on_the_datasheet_example_with_separate_read_transactions():
    words = [0x0000, *DATASHEET_C, 0x0000]
    words[7] = prom_crc4(words)  # the chip model's own CRC-4, independent of the driver
    dec = Ms5611Decoder(ground_samples=1)
    events = [_i2c(0, 0x77, "1e")]
    for n, w in enumerate(words):  # command and read as two transactions (other firmware)
        events += [_i2c(3000, 0x77, f"{0xA0 + 2 * n:02x}"), _i2c(3000, 0x77, "", f"{w:04x}")]
    events += [
        _i2c(4000, 0x77, "58"),  # D2, OSR 4096
        _i2c(5000, 0x77, "00", "000000"),  # read too early: not ready
        _i2c(14000, 0x77, "00", f"{8569150:06x}"),
        _i2c(15000, 0x77, "48"),  # D1, OSR 4096
        _i2c(25000, 0x77, "00", f"{9085466:06x}"),
        _i2c(26000, 0x77, "00", "ffffff"),  # nothing pending
        _i2c(27000, 0x77, "48", err="nack"),
    ]
    out = [r for e in events for r in dec(e)]
    # Datasheet: P = 100009 (1000.09 mbar), TEMP = 2007 (20.07 °C).
    assert len(out) == 1
    r = out[0]
    assert (r["t"], r["pressure_pa"], r["temperature_centi_c"], r["temperature_c"]) == (
        25000,
        100009,
        2007,
        20.07,
    )
    assert (r["d1"], r["d2"], r["altitude_m"], r["status"]) == (9085466, 8569150, 0.0, "ok")
    assert dec.prom == tuple(words)
    assert dec.stats["adc_not_ready"] == 1 and dec.stats["adc_without_conversion"] == 1
    assert dec.stats["nack"] == 1 and dec.ground_pa_q8 == 100009 << 8


def test_ms5611_decoder_refuses_a_bad_prom():
    words = [0x0000, *DATASHEET_C, 0x0000]
    words[7] = prom_crc4(words) ^ 0x5
    dec = Ms5611Decoder()
    events = [_i2c(0, 0x77, f"{0xA0 + 2 * n:02x}", f"{w:04x}") for n, w in enumerate(words)]
    events += [_i2c(1, 0x77, "50"), _i2c(2, 0x77, "00", "82c13e")]
    events += [_i2c(3, 0x77, "40"), _i2c(4, 0x77, "00", "8aa21a")]
    assert [r for e in events for r in dec(e)] == []
    assert dec.stats["prom_crc"] == 1 and dec.stats["no_prom"] == 1


def test_ist8310_decoder_register_image_bytewise_and_16_bit():
    dec = Ist8310Decoder(axes=(1, -2, 3))  # Betaflight's mapping
    out = []
    # 14-bit: X = 0x012C = 300 counts = 90.0 µT, Y = -2 counts, Z = 0x0FFF = 4095 counts.
    events = [_i2c(0, 0x0E, "00", "10"), _i2c(1, 0x0E, "0a01")]
    events += [_i2c(10, 0x0E, "02", "00112233445566")]  # DRDY clear: stale data
    events += [_i2c(11, 0x0E, "02", "01")]  # DRDY set, then the data byte by byte
    events += [
        _i2c(12, 0x0E, f"{reg:02x}", f"{v:02x}")
        for reg, v in zip(range(3, 9), (0x2C, 0x01, 0xFE, 0xFF, 0xFF, 0x0F), strict=True)
    ]
    for e in events:
        out += dec(e)
    assert dec.stats["not_ready"] == 1 and dec.stats["bad_id"] == 0
    assert len(out) == 1 and out[0]["raw"] == [300, -2, 4095]
    assert out[0]["field_ut"] == [90.0, -0.6, 1228.5] and out[0]["body_ut"] == [90.0, 0.6, 1228.5]
    assert out[0]["status"] == "ok" and out[0]["res16"] is False
    # CNTL3 = 0x70 (PX4's 16-bit mode, 1320 LSB/G): 1320 counts = 100 µT; DOR flagged.
    for e in (
        _i2c(20, 0x0E, "0d70"),
        _i2c(21, 0x0E, "0a01"),
        _i2c(30, 0x0E, "02", "0328050000d8fa"),
    ):
        out += dec(e)
    assert out[1]["raw"] == [1320, 0, -1320] and out[1]["res16"] is True
    assert out[1]["field_ut"] == [100.0, 0.0, -100.0] and out[1]["status"] == "overrun"
    # A saturated axis (14-bit Z at its code limit 8191 = 0x1FFF), and a wrong WHO_AM_I.
    for e in (
        _i2c(40, 0x0E, "0d00"),
        _i2c(41, 0x0E, "03", "00000000ff1f"),
        _i2c(42, 0x0E, "00", "22"),
    ):
        out += dec(e)
    assert out[2]["status"] == "saturated" and dec.stats["bad_id"] == 1


def test_gnss_decoder_drops_a_frame_begun_before_a_baud_change_and_lists_tx():
    capture = (DATA / "ublox-neo-m8n.log").read_bytes()
    start = capture.index(b"\xb5\x62\x01\x07")  # the first NAV-PVT: 6 + 92 + 2 bytes
    pvt = capture[start : start + 100]
    dec = GnssDecoder()
    out = dec(UartEvent(10, "gps", "rx", pvt[:40]))
    out += dec(BaudEvent(11, "gps", 115200))  # as the driver, forget the partial frame
    out += dec(UartEvent(12, "gps", "rx", pvt[40:] + pvt))
    out += dec(UartEvent(13, "gps", "tx", ubx.cfg_rate(100) + ubx.cfg_nav5(dyn_model=7)))
    assert [r["t"] for r in out] == [12] and out[0]["lat_e7"] == -349062263
    assert dec.stats["baud_changes"] == 1 and dec.baud == 115200
    assert dec.stats["tx:CFG-RATE"] == 1 and dec.stats["tx:CFG-NAV5"] == 1


# -- rerun ------------------------------------------------------------------------------------


def test_rerun_of_an_unmodified_log_reproduces_every_snapshot(recorded):
    path, live, pubs = recorded
    again = Publications()
    result = rerun(path, keep_snapshots=True, observe=again)
    assert result.ok and result.ended == "complete" and result.divergence is None
    assert result.ticks == live.ticks and result.last_t == live.end_us
    assert result.trace.changes == live.trace.changes
    assert result.trace.digest == live.trace.digest and result.trace.count > 1000
    assert (again.baro, again.mag) == (pubs.baro, pubs.mag)
    s = result.summary
    assert s.events_replayed == live.events - 1  # all but the initial baud event
    assert s.remaining == 0 and s.ignored == 0
    assert s.errors["nack"] == 4 and s.i2c_errors == s.errors["nack"] + s.errors["stuck"]
    assert result.drivers.gnss.stats["exceptions"] == 0


def _edit_line(lines: list[str], match: str, nth: int, edit) -> tuple[int, dict]:
    hits = [i for i, line in enumerate(lines) if match in line]
    i = hits[nth]
    obj = json.loads(lines[i])
    edited = edit(dict(obj))
    lines[i] = json.dumps(edited) + "\n"
    return i, obj


def test_rerun_reports_an_edited_i2c_write(recorded, tmp_path):
    path, live, _ = recorded
    lines = _lines(path)
    _, original = _edit_line(
        lines, '"addr": 119, "wr": "44"', 200, lambda o: {**o, "wr": "42"}
    )  # a D1 conversion at OSR 1024 turned into OSR 512
    result = rerun(_write(tmp_path / "edited.cqlog", lines), keep_snapshots=True)
    d = result.divergence
    assert not result.ok and result.ended == "divergence"
    assert (d.kind, d.t_us, d.device) == ("write", original["t"], "i2c0:0x77")
    assert (d.expected, d.actual) == (b"\x42", b"\x44")
    assert result.trace.changes == [c for c in live.trace.changes if c[0] < d.t_us]
    assert f"divergence (write) at t={d.t_us} µs on i2c0:0x77" in str(d)


def test_rerun_reports_an_edited_uart_write(recorded, tmp_path):
    path, _, _ = recorded
    lines = _lines(path)

    def flip(o: dict) -> dict:
        data = bytearray.fromhex(o["data"])
        data[6] ^= 0x01  # CFG-RATE measRate low byte
        return {**o, "data": data.hex()}

    _, original = _edit_line(lines, '"dir": "tx", "data": "b5620608', 0, flip)
    result = rerun(_write(tmp_path / "edited.cqlog", lines))
    d = result.divergence
    assert (d.kind, d.t_us, d.device) == ("write", original["t"], "uart:gps")
    assert d.actual == bytes.fromhex(original["data"])
    assert [i for i in range(len(d.actual)) if d.actual[i] != d.expected[i]] == [6]


@pytest.mark.parametrize(
    ("override", "device", "cmd", "expected", "actual"),
    [
        ({"baro.osr": 4096}, "i2c0:0x77", '"addr": 119, "wr": "54"', "54", "58"),
        ({"mag.res16": True}, "i2c0:0x0e", '"addr": 14, "wr": "0d00"', "0d00", "0d70"),
    ],
)
def test_rerun_with_a_changed_parameter_diverges_at_the_first_differing_write(
    recorded, override, device, cmd, expected, actual
):
    path, _, _ = recorded
    first = next(json.loads(line) for line in _lines(path) if cmd in line)
    result = rerun(path, params=override)
    d = result.divergence
    assert (d.kind, d.t_us, d.device) == ("write", first["t"], device)
    assert (d.expected.hex(), d.actual.hex()) == (expected, actual)


@pytest.mark.parametrize("cut", ["mid-line", "line boundary"])
def test_truncated_log_decodes_and_reruns_to_its_last_complete_event(
    recorded, decoded, tmp_path, cut
):
    path, live, _ = recorded
    _, full = decoded
    lines = _lines(path)
    k = int(len(lines) * 0.6)
    if cut == "mid-line":
        text = "".join(lines[:k]) + lines[k][: len(lines[k]) // 2]
    else:
        text = "".join(lines[:k])  # no end marker: the writer was killed between lines
    short = tmp_path / "short.cqlog"
    short.write_text(text)
    t_last = json.loads(lines[k - 1])["t"]

    decoder = LogDecoder(short)
    part = list(decoder)
    assert decoder.reader.truncated is (cut == "mid-line")
    assert decoder.reader.events_read == k - 1 and not decoder.reader.complete
    assert part == full[: len(part)]
    assert all(r["t"] <= t_last for r in part)
    assert len(part) >= sum(r["t"] < t_last for r in full) > 500

    result = rerun(short, keep_snapshots=True)
    assert result.ok and result.ended == "end of log"
    assert result.truncated is (cut == "mid-line") and not result.complete
    before = [c for c in live.trace.changes if c[0] < t_last]
    assert result.trace.changes == live.trace.changes[: len(result.trace.changes)]
    assert result.trace.changes[: len(before)] == before and result.last_t <= t_last


def test_rerun_without_tick_info_starts_at_the_first_event(tmp_path):
    path = tmp_path / "late.cqlog"
    live = record(path, scenario="hover", seconds=1.0, start_us=5_000_000, seed=3)
    lines = _lines(path)
    header = json.loads(lines[0])
    del header["info"]  # as a log from elsewhere: no tick plan
    lines[0] = json.dumps(header) + "\n"
    result = rerun(_write(path, lines))
    assert result.ok and result.ended == "complete"
    assert (result.first_t, result.last_t, result.ticks) == (5_000_000, 5_999_000, 1000)
    assert result.trace.digest == live.trace.digest


def test_record_scenarios_and_bad_arguments(tmp_path):
    assert SCENARIOS == ("survey", "hover")
    out = io.StringIO()
    result = record(out, scenario="hover", seconds=0.5, noise=False, seed=2)
    assert result.ticks == 500 and result.end_us == 499_000
    log = read_log(io.BytesIO(out.getvalue().encode()))
    assert log.header["info"]["scenario"] == "hover" and log.header["info"]["noise"] is False
    assert len(log.events) == result.events and log.end.t == 499_000
    with pytest.raises(ValueError, match="unknown scenario 'loop'"):
        record(io.StringIO(), scenario="loop")
    with pytest.raises(ValueError, match="must be positive"):
        record(io.StringIO(), seconds=0)
    with pytest.raises(ValueError, match="unknown parameter"):
        record(io.StringIO(), seconds=1, params={"baro.nope": 1})


# -- raw GNSS captures ------------------------------------------------------------------------


def test_gps_raw_ubx_capture_matches_pyubx2_and_gpsd():
    with open(DATA / "ublox-neo-m8n.log", "rb") as f:
        records, decoder = decode_gps_raw(f)
        ours = list(records)
    with open(DATA / "ublox-neo-m8n.log", "rb") as f:
        theirs = [
            m
            for _, m in UBXReader(f, protfilter=UBX_PROTOCOL, quitonerror=0)
            if m is not None and m.identity == "NAV-PVT"
        ]
    assert [r["msg"] for r in ours] == ["NAV-PVT"] * 24 == [m.identity for m in theirs]
    for r, m in zip(ours, theirs, strict=True):
        assert r["t"] is None and r["usable"] and r["fix_type"] == m.fixType == 3
        assert (r["lat_e7"], r["lon_e7"]) == (round(m.lat * 1e7), round(m.lon * 1e7))
        assert (r["height_msl_mm"], r["height_mm"]) == (m.hMSL, m.height)
        assert (r["h_acc_mm"], r["num_sv"], r["itow_ms"]) == (m.hAcc, m.numSV, m.iTOW)
    # gpsd's decode of the same capture (ublox-neo-m8n.log.chk), its first TPV, 08:50:01.000
    # (iTOW 291019000; the receiver's UTC is 08:50:00.9999 with nano < 0, gpsd rounds):
    # lat -34.9062266, lon 138.6081199, altMSL 28.849 m, altHAE 25.378 m.
    at_0801 = next(r for r in ours if r["itow_ms"] == 291_019_000)
    assert at_0801["utc_time_us"] == (8 * 3600 + 50 * 60 + 1) * 10**6 - 100
    assert (at_0801["lat_e7"], at_0801["lon_e7"]) == (-349062266, 1386081199)
    assert (at_0801["height_msl_mm"], at_0801["height_mm"]) == (28849, 25378)
    assert ours[0]["ned_m"] == [0.0, 0.0, 0.0]  # the first fix is home
    assert decoder.stats["rx:NAV-TIMEGPS"] == 23 and decoder.stats["rx:NAV-SAT"] == 5


def test_gps_raw_nmea_capture_matches_pynmeagps_and_gpsd():
    with open(DATA / "neo-m8n.log", "rb") as f:
        ours = list(decode_gps_raw(f)[0])
    with open(DATA / "neo-m8n.log", "rb") as f:
        theirs = [m for _, m in NMEAReader(f, quitonerror=0) if m is not None and m.msgID == "GGA"]
    assert len(ours) == len(theirs) == 23
    for r, m in zip(ours, theirs, strict=True):
        assert (r["msg"], r["talker"], r["with_rmc"], r["usable"]) == ("GGA", "GN", True, True)
        assert (r["lat_e7"], r["lon_e7"]) == (round(m.lat * 1e7), round(m.lon * 1e7))
        assert (r["height_msl_mm"], r["num_sv"]) == (round(m.alt * 1000), m.numSV)
        assert r["vel_n_mm_s"] == r["vel_e_mm_s"] == 0  # RMC has a speed but no course
    # gpsd (neo-m8n.log.chk), first 3D TPV at 17:19:26: lat 44.0690105, lon -121.314246333,
    # altMSL 1147.2 m, altHAE 1125.9 m.
    assert (ours[0]["lat_e7"], ours[0]["lon_e7"]) == (440690105, -1213142463)
    assert (ours[0]["height_msl_mm"], ours[0]["height_mm"]) == (1147200, 1125900)
    assert ours[0]["date"] == [2015, 3, 18] and ours[0]["utc_time_us"] == 62366 * 10**6


def test_gps_raw_mixed_capture(capsys):
    code = cli.main(["replay", "--json", "--gps-raw", str(DATA / "pygpsdata-MIXED3.log")])
    out, err = capsys.readouterr()
    records = [json.loads(line) for line in out.splitlines()]
    assert code == 0
    assert [r["msg"] for r in records] == ["NAV-PVT", "GGA", "NAV-PVT", "GGA", "NAV-PVT"]
    assert records[1]["lat_e7"] == round((53 + 27.043 / 60) * 1e7)  # 5327.04300,N
    assert records[1]["with_rmc"] is False and records[1]["num_sv"] == 7
    assert err.startswith("5 fixes from 560 bytes") and "GPGSA: 2" in err


# -- the CLI ----------------------------------------------------------------------------------


def test_cli_decode_text_and_json_match_the_records(recorded, decoded, capsys):
    path, _, _ = recorded
    _, records = decoded
    assert cli.main(["replay", "--json", str(path)]) == 0
    out, err = capsys.readouterr()
    assert [json.loads(line) for line in out.splitlines()] == json.loads(json.dumps(records))
    assert err.splitlines()[0].startswith(f"{len(records)} measurements")
    assert cli.main(["replay", "--decode", str(path)]) == 0
    out, _ = capsys.readouterr()
    lines = out.splitlines()
    assert lines == [format_record(r) for r in records]
    first_mag = next(line for line in lines if " ist8310 " in line)
    assert first_mag.startswith("t=") and "field_ut=(" in first_mag and "status=ok" in first_mag


def test_cli_record_then_rerun_prints_the_same_digest(tmp_path, capsys):
    log = tmp_path / "hover.cqlog"
    argv = ["record", "--out", str(log), "--scenario", "hover", "--seconds", "2", "--seed", "9"]
    assert cli.main(argv) == 0
    out, _ = capsys.readouterr()
    assert out.startswith(f"recorded hover, 2 s (2000 ticks of 1000 µs, seed 9, noise on) to {log}")
    digest = out.split("digest ")[1].split()[0]
    assert cli.main(["replay", "--rerun", str(log)]) == 0
    out, _ = capsys.readouterr()
    assert out.startswith(f"rerun of {log}: ok (complete), no divergence")
    assert f"digest {digest}" in out
    assert cli.main(["replay", "--rerun", "--json", str(log)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["ok"] is True and report["snapshot_digest"] == digest
    assert report["summary"]["divergence"] is None and report["ticks"] == 2000


def test_cli_rerun_divergence_exits_1_with_time_device_and_bytes(recorded, tmp_path, capsys):
    path, _, _ = recorded
    lines = _lines(path)
    _, original = _edit_line(lines, '"addr": 14, "wr": "0a01"', 50, lambda o: {**o, "wr": "0a00"})
    edited = _write(tmp_path / "edited.cqlog", lines)
    assert cli.main(["replay", "--rerun", str(edited)]) == 1
    out = capsys.readouterr().out
    assert "DIVERGED" in out
    assert (
        f"divergence (write) at t={original['t']} µs on i2c0:0x0e: different bytes written; "
        "expected 0a00, got 0a01"
    ) in out
    assert cli.main(["replay", "--rerun", "--json", str(edited)]) == 1
    report = json.loads(capsys.readouterr().out)
    assert report["ok"] is False and report["ended"] == "divergence"
    assert report["summary"]["divergence"]["t"] == original["t"]
    assert report["summary"]["divergence"]["expected"] == "0a00"


def _one_error_line(capsys, argv) -> str:
    assert cli.main(argv) == 1
    captured = capsys.readouterr()
    err = captured.err.splitlines()
    assert len(err) == 1 and err[0].startswith("corequad-sim: error: "), captured.err
    return err[0]


def test_cli_error_paths(recorded, tmp_path, capsys):
    path, _, _ = recorded
    missing = str(tmp_path / "nope.cqlog")
    for mode in ("--decode", "--rerun"):
        line = _one_error_line(capsys, ["replay", mode, missing])
        assert "cannot read log" in line and "No such file" in line
        line = _one_error_line(capsys, ["replay", mode, str(DATA / "neo-m8n.log")])
        assert "not a cqlog file" in line or "not JSON" in line
    lines = _lines(path)
    lines[500] = lines[500][:20] + "garbage\n"
    corrupt = _write(tmp_path / "corrupt.cqlog", lines)
    for mode in ("--decode", "--rerun"):
        assert "line 501 is not JSON" in _one_error_line(capsys, ["replay", mode, str(corrupt)])
    bad_params = tmp_path / "params.cqlog"
    with LogWriter(bad_params, source="sim", params={"baro.osr": 1000}) as w:
        w.i2c(0, 0, 0x77, b"\x1e", b"")
    assert "baro.osr" in _one_error_line(capsys, ["replay", "--rerun", str(bad_params)])
    line = _one_error_line(capsys, ["replay", "--gps-raw", missing])
    assert "cannot read capture" in line
    line = _one_error_line(capsys, ["record", "--out", str(tmp_path / "no" / "dir.cqlog")])
    assert "cannot write" in line


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["replay"], "a LOG (or --gps-raw FILE) is required"),
        (["replay", "x.cqlog", "--gps-raw", "y.ubx"], "not both"),
        (["replay", "--rerun", "--gps-raw", "y.ubx"], "--rerun needs a cqlog"),
        (["replay", "--decode", "--rerun", "x.cqlog"], "not allowed with argument"),
        (["record"], "the following arguments are required: --out"),
        (["record", "--out", "x", "--seconds", "0"], "not a positive number"),
        (["record", "--out", "x", "--seconds", "soon"], "'soon' is not a number"),
        (["record", "--out", "x", "--scenario", "loop"], "invalid choice: 'loop'"),
    ],
)
def test_cli_bad_arguments_exit_2(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert message in err and len(err.splitlines()) == 1
