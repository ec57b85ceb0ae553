"""NEO-M8 driver (firmware_ref.drivers.neo_m8) against the virtual receiver
(sim_bridge.devices.neo_m8) over a simulated UART, plus the pure fix and NED functions
against real captures, pyubx2/pynmeagps/gpsd, the §3.5 byte vectors and an ECEF reference."""

import json
import math
import random
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pynmeagps import NMEAReader
from pyubx2 import UBXReader

from firmware_ref import fixed as fx
from firmware_ref.drivers.base import Health
from firmware_ref.drivers.neo_m8 import (
    GnssFix,
    NeoM8,
    fix_from_nav_pvt,
    fix_from_nmea,
    make_home,
    ned_from_fix,
    velocity_ned,
)
from firmware_ref.hal import HalError
from firmware_ref.params import Params
from protocol import nmea, ubx
from protocol.crc import xor8
from protocol.gnss import GnssParser
from protocol.nmea import NmeaParser
from sim_bridge.devices.neo_m8 import NeoM8Device
from sim_bridge.devices.uart import UartLink
from sim_bridge.world.clock import SimClock
from sim_bridge.world.environment import World
from sim_bridge.world.truth import ScriptedTruth

DATA = Path(__file__).resolve().parents[2] / "data"
Q16 = 65536.0


def vec(text: str) -> bytes:
    return bytes.fromhex(text.replace(" ", ""))


# sensors.md §3.5, byte-exact
PRT_115200 = vec(
    "B5 62 06 00 14 00 01 00 00 00 D0 08 00 00 00 C2 01 00 07 00 01 00 00 00 00 00 BE 72"
)
RATE_200 = vec("B5 62 06 08 06 00 C8 00 01 00 01 00 DE 6A")
MSG_PVT_UART1 = vec("B5 62 06 01 08 00 01 07 00 01 00 00 00 00 18 E1")
MSG_GSV_OFF = vec("B5 62 06 01 03 00 F0 03 00 FD 15")
NAV5_DYN7 = vec("B5 62 06 24 24 00 01 00 07" + "00" * 33 + "56 D6")
ACK_CFG_PRT = vec("B5 62 05 01 02 00 06 00 0E 37")
NAK_CFG_MSG = vec("B5 62 05 00 02 00 06 01 0E 33")


class SpyUart:
    """The host end of the link, recording every write with the time and the rate."""

    def __init__(self, uart, clock):
        self._uart = uart
        self._clock = clock
        self.writes = []

    def read(self, max_bytes=4096):
        return self._uart.read(max_bytes)

    def write(self, data):
        self.writes.append((self._clock.now_us(), self._uart.baudrate, bytes(data)))
        self._uart.write(data)

    @property
    def baudrate(self):
        return self._uart.baudrate

    def set_baudrate(self, baud):
        self._uart.set_baudrate(baud)


class Rig:
    """Clock, line, receiver and driver, stepped together at 1 kHz."""

    def __init__(self, truth=None, *, device_baud=9600, params=None, host_buffer=1024, **dev):
        self.clock = SimClock()
        self.link = UartLink(self.clock, 9600, device_baud, host_buffer=host_buffer)
        self.spy = SpyUart(self.link.host, self.clock)
        self.truth = truth or ScriptedTruth.hover(600.0)
        self.device = NeoM8Device(self.truth, self.link.device, self.clock, **dev)
        self.driver = NeoM8(self.spy, Params(params or {}))
        self.t = 0

    def step(self, driver=True):
        self.t += 1000
        self.clock.set(self.t)
        self.device.update(self.t)
        if driver:
            self.driver.update(self.t)

    def run(self, seconds, driver=True, each=None):
        end = self.t + round(seconds * 1e6)
        while self.t < end:
            self.step(driver)
            if each is not None:
                each(self.t)

    def run_until(self, condition, timeout_s):
        """Step until condition() holds; return the time in seconds (None at the timeout)."""
        end = self.t + round(timeout_s * 1e6)
        while self.t < end:
            self.step()
            if condition():
                return self.t / 1e6
        return None

    def home_at_world_origin(self):
        w = self.truth.world
        self.driver.set_home(
            round(w.home_lat_deg * 1e7), round(w.home_lon_deg * 1e7), round(w.home_alt_msl_m * 1e3)
        )


def pyubx(frame):
    return UBXReader.parse(frame)


# -- the start-up handshake ------------------------------------------------------------------


def test_handshake_from_factory_state_configures_receiver_and_gives_ubx_fixes():
    rig = Rig(ttff_s=1.0)
    drv, dev = rig.driver, rig.device
    assert drv.health == Health.INIT
    t_done = rig.run_until(lambda: drv.configured, 2.0)
    assert t_done is not None and t_done < 0.6  # 0.25 s lost at 115200, then 9600 answers
    assert drv.state == "run" and drv.failed_steps == []
    assert drv.baud == dev.baud == 115200
    assert (dev.in_proto, dev.out_proto) == (0x0007, 0x0001)
    assert (dev.meas_rate_ms, dev.nav_rate, dev.dyn_model) == (100, 1, 7)
    assert dev.msg_rate("NAV-PVT") == 1
    assert all(dev.msg_rate(f"NMEA-{s}") == 0 for s in ("GGA", "GLL", "GSA", "GSV", "RMC", "VTG"))
    assert drv.stats["acks"] == 3 + len(drv.steps) and drv.stats["naks"] == 0
    assert drv.stats["switch_acked"] == 1 and drv.stats["baud_switches"] == 1
    assert drv.health == Health.INIT and drv.gnss_ok == 0  # configured, no fix yet
    t_fix = rig.run_until(lambda: drv.gnss_ok, 2.0)
    assert t_fix is not None and drv.health == Health.OK and drv.source == "ubx"
    seq = drv.seq
    rig.run(1.0)
    assert 9 <= drv.seq - seq <= 11  # 10 Hz
    assert drv.stats["fix_timeouts"] == 0


def test_configuration_bytes_are_the_reference_vectors():
    rig = Rig(params={"gps.meas_rate_ms": 200})
    rig.run_until(lambda: rig.driver.configured, 2.0)
    writes = [(baud, frame) for _, baud, frame in rig.spy.writes]
    # probe at the configured rate first (nobody there), then at 9600 with baud 9600
    assert writes[0] == (115200, PRT_115200)
    baud, probe = writes[1]
    prt = pyubx(probe)
    assert baud == 9600 and prt.identity == "CFG-PRT" and prt.baudRate == 9600
    assert (prt.portID, prt.charLen, prt.parity, prt.nStopBits) == (1, 3, 4, 0)
    assert (prt.inUBX, prt.inNMEA, prt.inRTCM, prt.outUBX, prt.outNMEA) == (1, 1, 1, 1, 0)
    assert probe[6:] != PRT_115200[6:] and probe[:6] == PRT_115200[:6]
    assert writes[2] == (9600, PRT_115200)  # the switch, sent at the old rate
    assert writes[3] == (115200, PRT_115200)  # verified at the new one
    config = [frame for baud, frame in writes[4:]]
    assert all(baud == 115200 for baud, _ in writes[4:])
    assert config[0] == RATE_200
    assert config[1] == MSG_PVT_UART1
    nmea_off = config[2:8]
    assert MSG_GSV_OFF in nmea_off
    for frame, sentence in zip(nmea_off, ("GGA", "GLL", "GSA", "GSV", "RMC", "VTG"), strict=True):
        m = pyubx(frame)
        assert m.identity == "CFG-MSG" and len(m.payload) == 3 and m.payload[2] == 0
        assert (m.msgClass, m.msgID) == ubx.MESSAGE_IDS[f"NMEA-{sentence}"]
    assert config[8] == NAV5_DYN7
    assert len(config) == 9


def test_default_cfg_rate_is_100_ms_per_pyubx2():
    rate = pyubx(dict(NeoM8(UartLink(SimClock()).host, Params()).steps)["CFG-RATE"])
    assert (rate.measRate, rate.navRate, rate.timeRef) == (100, 1, 1)


def test_handshake_completes_when_the_receiver_drops_the_first_ack():
    rig = Rig(drop_acks=1)
    drv = rig.driver
    t_done = rig.run_until(lambda: drv.configured, 6.0)
    assert t_done is not None and drv.failed_steps == []
    assert rig.device.stats["acks_dropped"] == 1
    assert drv.stats["probes"] > 2 and drv.baud == rig.device.baud == 115200
    assert rig.run_until(lambda: drv.gnss_ok, 3.0) is not None and drv.health == Health.OK


def test_a_dropped_config_ack_is_retried():
    rig = Rig()
    drv = rig.driver
    rig.run_until(lambda: drv.state == "config", 2.0)
    rig.device.drop_acks = 1  # the ACK of CFG-RATE
    assert rig.run_until(lambda: drv.configured, 2.0) is not None
    assert drv.stats["timeouts"] >= 1 and drv.stats["retries"] >= 1
    assert drv.failed_steps == [] and rig.device.meas_rate_ms == 100


def test_handshake_when_the_receiver_changes_rate_without_an_ack():
    rig = Rig(ack_baud_change=False)
    drv = rig.driver
    assert rig.run_until(lambda: drv.configured, 2.0) is not None
    assert drv.stats["switch_unacked"] == 1 and drv.stats["switch_acked"] == 0
    assert rig.device.stats["acks_lost_to_baud_change"] == 1
    # the switch waited for the CFG-PRT frame (28 B) and a possible ACK (10 B) at 9600
    (t_switch, _, _), (t_verify, baud, _) = rig.spy.writes[2], rig.spy.writes[3]
    assert baud == 115200 and t_verify - t_switch >= (28 + 10) * 10 / 9600 * 1e6


def test_receiver_already_at_115200_is_configured_without_a_switch():
    rig = Rig(device_baud=115200)
    drv = rig.driver
    t_done = rig.run_until(lambda: drv.configured, 1.0)
    assert t_done is not None and t_done < 0.1
    assert drv.stats["baud_switches"] == 0 and drv.stats["probes"] == 1
    assert all(baud == 115200 for _, baud, _ in rig.spy.writes)


def test_receiver_at_38400_is_found_by_autobaud():
    rig = Rig(device_baud=38400)
    assert rig.run_until(lambda: rig.driver.configured, 3.0) is not None
    assert rig.device.baud == 115200 and rig.driver.stats["probes"] == 3


def test_a_receiver_already_talking_nmea_acks_behind_its_epoch():
    rig = Rig(ttff_s=0.0)
    rig.run(3.3, driver=False)  # the receiver is in the middle of a 9600-baud NMEA epoch
    drv = rig.driver
    assert rig.run_until(lambda: drv.configured, 3.0) is not None
    assert drv.stats["retries"] == 0 and drv.failed_steps == []


def test_ack_nak_is_counted_and_the_configuration_continues():
    rig = Rig(nak={"CFG-NAV5"})
    drv = rig.driver
    assert rig.run_until(lambda: drv.configured, 2.0) is not None
    assert drv.failed_steps == ["CFG-NAV5"] and drv.stats["naks"] == 1
    assert drv.stats["steps_failed"] == 1 and rig.device.dyn_model == 0
    assert rig.run_until(lambda: drv.gnss_ok, 2.0) is not None and drv.health == Health.OK


def test_refused_nav_pvt_keeps_the_nmea_output_and_runs_on_it():
    rig = Rig(nak={"CFG-MSG"}, ttff_s=0.0)  # e.g. a u-blox 6 sold as an M8: no NAV-PVT
    drv, dev = rig.driver, rig.device
    assert rig.run_until(lambda: drv.configured, 2.0) is not None
    assert drv.failed_steps == ["CFG-MSG NAV-PVT"] and drv.stats["naks"] == 1
    assert dev.out_proto == 0x0003 and dev.dyn_model == 7 and dev.meas_rate_ms == 100
    assert rig.run_until(lambda: drv.gnss_ok, 1.0) is not None
    assert drv.source == "nmea" and drv.health == Health.DEGRADED
    seq = drv.seq
    rig.run(1.0)
    assert 9 <= drv.seq - seq <= 11  # the NMEA set now comes at the 10 Hz solution rate


def test_refused_cfg_rate_leaves_1_hz_fixes_without_false_timeouts():
    rig = Rig(min_meas_ms=200)  # a receiver that cannot do 10 Hz
    drv = rig.driver
    assert rig.run_until(lambda: drv.gnss_ok, 3.0) is not None
    assert drv.failed_steps == ["CFG-RATE"] and rig.device.meas_rate_ms == 1000
    seq, lost = drv.seq, []
    rig.run(5.0, each=lambda t: lost.append(t) if not drv.gnss_ok else None)
    assert lost == [] and 4 <= drv.seq - seq <= 6 and drv.stats["fix_timeouts"] == 0


def test_nmea_fallback_when_the_receiver_ignores_configuration():
    rig = Rig(ignore_config=True, ttff_s=1.0)
    drv = rig.driver
    rig.home_at_world_origin()
    assert rig.run_until(lambda: drv.state == "run", 10.0) is not None
    assert not drv.configured and drv.stats["fallback"] == 1 and drv.baud == 9600
    rig.run(2.0)
    assert drv.gnss_ok == 1 and drv.source == "nmea" and drv.health == Health.DEGRADED
    fix = drv.fix
    assert fix.fix_type == 3 and fix.fix_ok and fix.num_sv == 12 and fix.itow_ms is None
    truth = rig.truth.sample(rig.t).pos  # hover: (0, 0, -2)
    got = (drv.gnss_n / Q16, drv.gnss_e / Q16, drv.gnss_d / Q16)
    for axis in range(3):
        assert abs(got[axis] - truth[axis]) < 0.35  # noise 2σ 0.15 m, GGA alt to 0.1 m
    probes = drv.stats["probes"]
    rig.run(10.5)
    assert drv.stats["probes"] == probes + 1  # UBX retried every gps.retry_config_ms
    assert drv.gnss_ok == 1 and drv.stats["fix_timeouts"] == 0


def test_silent_line_is_failed_and_recovers_when_a_receiver_appears():
    clock = SimClock()
    link = UartLink(clock, 9600, 9600)
    drv = NeoM8(link.host, Params())
    for t in range(1000, 5_000_000, 1000):
        clock.set(t)
        drv.update(t)
    assert drv.health == Health.FAILED and drv.stats["probe_cycles"] >= 2
    dev = NeoM8Device(ScriptedTruth.hover(60), link.device, clock, ttff_s=0.0)
    t = clock.now_us()
    for _ in range(6000):
        t = clock.advance(1000)
        dev.update(t)
        drv.update(t)
    assert drv.configured and drv.health == Health.OK and drv.gnss_ok


def test_bad_dyn_model_parameter_is_rejected_naming_it():
    with pytest.raises(ValueError, match=r"gps\.dyn_model"):
        NeoM8(UartLink(SimClock()).host, Params({"gps.dyn_model": 1}))


# -- fixes: pure functions against real captures and independent decoders -------------------


def test_fix_from_nav_pvt_matches_pyubx2_on_a_real_capture():
    data = (DATA / "pygpsdata-MIXED3.log").read_bytes()
    pvts = [m for m in GnssParser().feed(data) if m.protocol == "ubx" and m.name == "NAV-PVT"]
    assert len(pvts) == 3
    for msg in pvts:
        fix, ref = fix_from_nav_pvt(msg), pyubx(msg.raw)
        assert fix.source == "ubx" and fix.usable
        assert (fix.lat_e7, fix.lon_e7) == (round(ref.lat * 1e7), round(ref.lon * 1e7))
        assert (fix.height_msl_mm, fix.height_mm) == (ref.hMSL, ref.height)
        assert (fix.vel_n_mm_s, fix.vel_e_mm_s, fix.vel_d_mm_s) == (ref.velN, ref.velE, ref.velD)
        assert (fix.h_acc_mm, fix.v_acc_mm, fix.s_acc_mm_s) == (ref.hAcc, ref.vAcc, ref.sAcc)
        assert (fix.fix_type, fix.fix_ok, fix.num_sv) == (ref.fixType, bool(ref.gnssFixOk), 7)
        assert fix.date == (ref.year, ref.month, ref.day)
        # nano is negative here: 08:02:47 - 175 µs
        assert ref.nano < 0
        hms = (ref.hour * 60 + ref.min) * 60 + ref.second
        assert fix.utc_time_us == hms * 1_000_000 - (-ref.nano // 1000)
    with pytest.raises(ValueError):
        fix_from_nav_pvt(ubx.decode(ubx.poll("NAV-PVT")))


def tpv_reports():
    """gpsd's decoded TPV reports with altitude, by time of day (neo-m8n.log.chk)."""
    reports = {}
    for line in (DATA / "neo-m8n.log.chk").read_text().splitlines():
        if line.startswith("{") and '"altMSL"' in line:
            r = json.loads(line)
            h, m, s = r["time"][11:19].split(":")
            reports[((int(h) * 60 + int(m)) * 60 + int(s)) * 1_000_000] = r
    return reports


def text_sentence(data: bytes):
    """A sentence as the driver frames it: numbers kept as text."""
    return nmea.decode(data, numbers=False)


def test_fix_from_nmea_matches_gpsd_on_the_bn880_capture():
    reports = tpv_reports()
    rmc, checked = None, 0
    for msg in NmeaParser(numbers=False).feed((DATA / "neo-m8n.log").read_bytes()):
        if msg.name == "RMC":
            rmc = msg
        elif msg.name == "GGA":
            assert rmc is not None and rmc.fields["time"] == msg.fields["time"]
            fix = fix_from_nmea(msg, rmc)
            ref = reports.get(fix.utc_time_us)
            if ref is None:  # gpsd reports an epoch when the next begins: not the last one
                assert fix.utc_time_us == max(reports) + 1_000_000
                continue
            assert fix.source == "nmea" and fix.usable and fix.fix_type == ref["mode"] == 3
            assert abs(fix.lat_e7 - ref["lat"] * 1e7) <= 0.5
            assert abs(fix.lon_e7 - ref["lon"] * 1e7) <= 0.5
            assert fix.height_msl_mm == round(ref["altMSL"] * 1000)
            assert fix.height_mm == round(ref["altHAE"] * 1000)
            speed = math.hypot(fix.vel_n_mm_s, fix.vel_e_mm_s) / 1000
            assert abs(speed - ref.get("speed", 0.0)) <= 0.0015 or rmc.fields["cog"] is None
            assert fix.date is not None and fix.date[1:] == (3, 18)  # 180315
            checked += 1
    assert checked == len(reports) == 22


def test_fix_from_nmea_cross_checked_with_pynmeagps():
    def check(gga_text, rmc_text):
        gga, rmc = nmea.decode(gga_text, numbers=False), nmea.decode(rmc_text, numbers=False)
        ref_gga = NMEAReader.parse(gga_text.decode())
        ref_rmc = NMEAReader.parse(rmc_text.decode())
        fix = fix_from_nmea(gga, rmc)
        assert abs(fix.lat_e7 - ref_gga.lat * 1e7) <= 0.5
        assert abs(fix.lon_e7 - ref_gga.lon * 1e7) <= 0.5
        assert fix.height_msl_mm == round(ref_gga.alt * 1000)
        knots_mm_s = ref_rmc.spd * 1852 / 3.6
        course = math.radians(ref_rmc.cog)
        assert abs(fix.vel_n_mm_s - knots_mm_s * math.cos(course)) <= 2
        assert abs(fix.vel_e_mm_s - knots_mm_s * math.sin(course)) <= 2
        return fix

    fix = check(
        nmea.build(
            "GN",
            "GGA",
            time="120000.00",
            lat="3952.20000",
            NS="N",
            lon="03245.00000",
            EW="E",
            quality=1,
            numSV=9,
            HDOP=0.9,
            alt=1002.3,
            altUnit="M",
            sep=36.0,
            sepUnit="M",
        ),
        nmea.build(
            "GN",
            "RMC",
            time="120000.00",
            status="A",
            lat="3952.20000",
            NS="N",
            lon="03245.00000",
            EW="E",
            spd=7.5,
            cog=123.45,
            date="010624",
            posMode="A",
        ),
    )
    assert fix.usable and fix.vel_valid and fix.date == (2024, 6, 1)
    fix = check(
        nmea.build(
            "GN",
            "GGA",
            time="235959.50",
            lat="3352.10000",
            NS="S",
            lon="15112.30000",
            EW="W",
            quality=2,
            numSV=12,
            HDOP=1.1,
            alt=-5.5,
            altUnit="M",
            sep=20.0,
            sepUnit="M",
        ),
        nmea.build(
            "GN",
            "RMC",
            time="235959.50",
            status="A",
            lat="3352.10000",
            NS="S",
            lon="15112.30000",
            EW="W",
            spd=0.75,
            cog=301.0,
            date="311299",
            posMode="D",
        ),
    )
    assert fix.lat_e7 < 0 and fix.lon_e7 < 0 and fix.utc_time_us == 86_399_500_000


def test_nmea_without_fix_or_with_void_rmc_is_not_usable():
    no_fix = text_sentence(nmea.build("GN", "GGA", time="000001.00", quality=0, numSV=0))
    assert fix_from_nmea(no_fix).fix_type == 0 and not fix_from_nmea(no_fix).usable
    gga = text_sentence(
        nmea.build(
            "GN",
            "GGA",
            time="000001.00",
            lat="3952.2",
            NS="N",
            lon="03245.0",
            EW="E",
            quality=1,
            numSV=3,
            alt=10.0,
        )
    )
    assert fix_from_nmea(gga).fix_type == 2 and not fix_from_nmea(gga).usable  # 3 SVs: 2D
    void = text_sentence(nmea.build("GN", "RMC", time="000001.00", status="V", posMode="N"))
    good = text_sentence(
        nmea.build(
            "GN",
            "GGA",
            time="000001.00",
            lat="3952.2",
            NS="N",
            lon="03245.0",
            EW="E",
            quality=1,
            numSV=5,
            alt=10.0,
        )
    )
    assert fix_from_nmea(good).usable and not fix_from_nmea(good, void).usable
    garbled = text_sentence(
        nmea.build(
            "GN",
            "GGA",
            time="000001.00",
            lat="9999.9",
            NS="N",
            lon="1",
            EW="E",
            quality=1,
            numSV=5,
            alt=1.0,
        )
    )
    assert not fix_from_nmea(garbled).usable


# -- fix -> local NED --------------------------------------------------------------------


A, F = 6378137.0, 1 / 298.257223563
E2 = F * (2 - F)


def ecef(lat_deg, lon_deg, h):
    phi, lam = math.radians(lat_deg), math.radians(lon_deg)
    n = A / math.sqrt(1 - E2 * math.sin(phi) ** 2)
    return (
        (n + h) * math.cos(phi) * math.cos(lam),
        (n + h) * math.cos(phi) * math.sin(lam),
        (n * (1 - E2) + h) * math.sin(phi),
    )


def tangent_ned(home, point):
    """The exact local tangent-plane NED of ``point`` (lat°, lon°, h) seen from ``home``."""
    d = [p - q for p, q in zip(ecef(*point), ecef(*home), strict=True)]
    phi, lam = math.radians(home[0]), math.radians(home[1])
    sp, cp, sl, cl = math.sin(phi), math.cos(phi), math.sin(lam), math.cos(lam)
    return (
        -sp * cl * d[0] - sp * sl * d[1] + cp * d[2],
        -sl * d[0] + cl * d[1],
        -cp * cl * d[0] - cp * sl * d[1] - sp * d[2],
    )


def a_fix(lat_e7, lon_e7, h_mm=0, vel=(0, 0, 0)):
    return GnssFix("ubx", 3, True, 12, lat_e7, lon_e7, h_mm, None, *vel, True, *[None] * 6)


@pytest.mark.parametrize(
    ("lat", "north_m", "east_m"),
    # length of 0.00001° of latitude / longitude on WGS-84 (the standard table: 110 574 m and
    # 111 320 m per degree at the equator, 111 132 m and 78 847 m at 45°)
    [(0.0, 1.10574, 1.11320), (45.0, 1.11132, 0.78847)],
)
def test_ned_of_known_offsets_matches_the_degree_table(lat, north_m, east_m):
    lat_e7 = round(lat * 1e7)
    home = make_home(lat_e7, 0, 0)
    n, _, _ = ned_from_fix(a_fix(lat_e7 + 100, 0), home)
    _, e, _ = ned_from_fix(a_fix(lat_e7, 100), home)
    assert abs(n / Q16 - north_m) < 2e-5 and abs(e / Q16 - east_m) < 2e-5


def test_ned_error_against_the_tangent_plane_over_the_flight_area():
    w = World()
    home_geo = (w.home_lat_deg, w.home_lon_deg, w.home_alt_msl_m)
    home = make_home(round(home_geo[0] * 1e7), round(home_geo[1] * 1e7), round(home_geo[2] * 1e3))
    worst = {100: 0.0, 300: 0.0, 1000: 0.0}
    for radius in worst:
        for k in range(16):
            bearing = 2 * math.pi * k / 16
            d_lat = radius * math.cos(bearing) / 111_000 * 1e7
            d_lon = radius * math.sin(bearing) / (111_000 * math.cos(math.radians(39.87))) * 1e7
            fix = a_fix(home.lat_e7 + round(d_lat), home.lon_e7 + round(d_lon), home.height_msl_mm)
            point = (fix.lat_e7 * 1e-7, fix.lon_e7 * 1e-7, home_geo[2])
            exact = tangent_ned((home.lat_e7 * 1e-7, home.lon_e7 * 1e-7, home_geo[2]), point)
            n, e, d = ned_from_fix(fix, home)
            assert d == 0  # down is the height difference, not the tangent plane's
            err = math.hypot(n / Q16 - exact[0], e / Q16 - exact[1])
            worst[radius] = max(worst[radius], err)
    assert worst[100] < 0.001 and worst[300] < 0.008 and worst[1000] < 0.085
    assert worst[1000] > 0.06  # the bound is real: the flat Earth does drift at 1 km


@settings(max_examples=200, deadline=None)
@given(
    lat=st.integers(-800_000_000, 800_000_000),
    lon=st.integers(-1_800_000_000, 1_800_000_000),
    d_n=st.floats(-100.0, 100.0),
    d_e=st.floats(-100.0, 100.0),
    d_h=st.integers(-100_000, 100_000),
)
def test_ned_within_2_mm_of_the_tangent_plane_inside_100_m(lat, lon, d_n, d_e, d_h):
    home = make_home(lat, lon, 500_000)
    cos_lat = math.cos(math.radians(lat * 1e-7))
    p_lat = lat + round(d_n / 111_000 * 1e7)
    p_lon = lon + round(d_e / (111_000 * cos_lat) * 1e7)
    if p_lon > 1_800_000_000:
        p_lon -= 3_600_000_000
    if p_lon < -1_800_000_000:
        p_lon += 3_600_000_000
    if abs(p_lat) > 900_000_000:
        return
    fix = a_fix(p_lat, p_lon, 500_000 + d_h)
    n, e, d = ned_from_fix(fix, home)
    exact = tangent_ned((lat * 1e-7, lon * 1e-7, 500.0), (p_lat * 1e-7, p_lon * 1e-7, 500.0))
    horizontal = math.hypot(exact[0], exact[1])
    # flat Earth against the plane: at most 0.577 d² tan φ / R (meridians converge, parallels
    # curve away), plus the Q16 rounding
    bound = 0.6 * horizontal**2 * abs(math.tan(math.radians(lat * 1e-7))) / 6.36e6 + 5e-5
    assert math.hypot(n / Q16 - exact[0], e / Q16 - exact[1]) < bound
    assert abs(d / Q16 + d_h / 1000) < 2e-5


def test_ned_wraps_across_the_antimeridian_and_velocity_converts():
    home = make_home(0, 1_799_999_000, 0)  # 179.9999° E
    _, e, _ = ned_from_fix(a_fix(0, -1_799_999_000), home)  # 179.9999° W: 0.0002° east
    assert abs(e / Q16 - 2 * 11.1320) < 1e-3
    vn, ve, vd = velocity_ned(a_fix(0, 0, 0, (1500, -250, 12)))
    assert (vn, ve, vd) == (fx.muldiv(1500, 65536, 1000), fx.muldiv(-250, 65536, 1000), 786)


# -- the driver over a flight ----------------------------------------------------------------


def test_survey_recovers_the_truth_within_the_noise_with_the_100_ms_delay():
    truth = ScriptedTruth.survey()
    rig = Rig(truth, ttff_s=1.0, seed=7)
    rig.home_at_world_origin()
    drv, dev = rig.driver, rig.device
    fixes = []
    seq = [drv.seq]

    def record(t):
        if drv.seq != seq[0]:
            seq[0] = drv.seq
            if drv.gnss_ok:
                fixes.append((t, drv.fix.itow_ms, drv.gnss_n, drv.gnss_e, drv.gnss_d, drv.gnss_vn))

    rig.run(truth.duration_s, each=record)
    assert drv.stats["fix_timeouts"] == 0
    assert len(fixes) > 10 * (truth.duration_s - 2)
    # residuals against the truth at the epoch each NAV-PVT describes
    res = [[], [], []]
    for _, itow, *ned in ((f[0], f[1], *f[2:5]) for f in fixes):
        pos = truth.sample(dev.epoch_us(itow)).pos
        for axis in range(3):
            res[axis].append(ned[axis] / Q16 - pos[axis])
    for axis in range(3):
        mean = sum(res[axis]) / len(res[axis])
        std = math.sqrt(sum((r - mean) ** 2 for r in res[axis]) / len(res[axis]))
        assert abs(mean) < 0.02 and 0.065 < std < 0.09  # σ = 0.075 m (0.15 m = 2σ)
        assert max(abs(r) for r in res[axis]) < 5 * 0.075

    # the delay: the fixes match the truth best about 100 ms (+ 8.7 ms on the line) late
    moving = [f for f in fixes if math.hypot(*truth.sample(f[0]).vel[:2]) > 1.0]
    assert len(moving) > 100

    def rms(lag_us):
        errs = []
        for t, _, n, e, *_ in moving:
            pos = truth.sample(t - lag_us).pos
            errs.append((n / Q16 - pos[0]) ** 2 + (e / Q16 - pos[1]) ** 2)
        return math.sqrt(sum(errs) / len(errs))

    lags = {lag: rms(lag * 1000) for lag in range(0, 201, 10)}
    best = min(lags, key=lags.get)
    assert 100 <= best <= 120 and lags[0] > 1.5 * lags[best]


def test_time_to_first_fix():
    rig = Rig(ttff_s=8.0)
    drv = rig.driver
    assert rig.run_until(lambda: drv.configured, 2.0) is not None
    rig.run(5.0)
    assert drv.gnss_ok == 0 and drv.health == Health.INIT and drv.stats["no_fix"] > 40
    assert drv.fix.fix_type == 0 and not drv.fix.fix_ok and drv.fix.num_sv < 3
    t_fix = rig.run_until(lambda: drv.gnss_ok, 5.0)
    assert t_fix is not None and 8.1 <= t_fix <= 8.12  # epoch at 8.0 s, sent 100 ms later
    assert drv.health == Health.OK and drv.fix.num_sv == 14


def test_dropout_makes_gnss_not_ok_and_degraded_then_recovers():
    rig = Rig(ttff_s=0.5)
    drv = rig.driver
    assert rig.run_until(lambda: drv.gnss_ok, 3.0) is not None
    t0 = rig.t
    rig.device.drop_out(t0 + 1_000_000, t0 + 3_000_000, num_sv=3)
    seqs = []
    t_lost = rig.run_until(lambda: seqs.append(drv.seq) or not drv.gnss_ok, 2.0)
    assert t_lost is not None and 1.1 <= t_lost - t0 / 1e6 <= 1.25
    assert drv.health == Health.DEGRADED and seqs[-1] == seqs[-2] + 1  # the loss is news
    assert drv.fix.num_sv == 3 and not drv.fix.usable
    t_back = rig.run_until(lambda: drv.gnss_ok, 3.0)
    assert t_back is not None and 3.1 <= t_back - t0 / 1e6 <= 3.25
    assert drv.health == Health.OK and drv.stats["fix_timeouts"] == 0


def test_silence_times_out_then_a_power_cycle_is_reconfigured():
    rig = Rig(ttff_s=0.5)
    drv, dev = rig.driver, rig.device
    assert rig.run_until(lambda: drv.gnss_ok, 3.0) is not None
    t0 = rig.t
    dev.mute(t0, t0 + 1_000_000)
    t_lost = rig.run_until(lambda: not drv.gnss_ok, 1.0)
    assert t_lost is not None and t_lost - t0 / 1e6 <= 0.35 and drv.stats["fix_timeouts"] == 1
    assert drv.health == Health.DEGRADED
    assert rig.run_until(lambda: drv.gnss_ok, 2.0) is not None and drv.health == Health.OK
    dev.power_cycle()  # back at 9600, NMEA only: the driver sees garbage at 115200
    assert dev.baud == 9600
    assert rig.run_until(lambda: drv.stats["reprobes"] == 1, 5.0) is not None
    assert rig.run_until(lambda: drv.configured and drv.gnss_ok, 5.0) is not None
    assert dev.baud == 115200 and drv.health == Health.OK and drv.stats["config_done"] == 2


# -- robustness --------------------------------------------------------------------------


class RandomUart:
    """A HAL UART fed by a seeded generator: garbage, with valid frames of every kind mixed
    in (random payloads with good checksums), and HAL errors now and then."""

    def __init__(self, seed):
        self.rng = random.Random(seed)
        self._baud = 9600
        self.sent = 0
        self.reads = 0

    def _chunk(self):
        rng = self.rng
        kind = rng.random()
        if kind < 0.6:
            return rng.randbytes(rng.randrange(0, 40))
        if kind < 0.7:
            acked = bytes((ubx.CFG, rng.choice((0x00, 0x01, 0x08, 0x24)))) if kind < 0.67 else b""
            return ubx.frame(ubx.ACK, rng.choice((0, 1, 1)), acked or rng.randbytes(2))
        if kind < 0.8:
            return ubx.frame(ubx.NAV, ubx.NAV_PVT, rng.randbytes(rng.choice((92, 92, 0, 91))))
        if kind < 0.9:  # well-formed GGA / RMC with random, often absurd, values
            return self._sentence()
        return ubx.frame(rng.randrange(256), rng.randrange(256), rng.randbytes(rng.randrange(9)))

    def _sentence(self):
        rng = self.rng
        pick = rng.choice

        def digits(n):
            return "".join(pick("0123456789") for _ in range(n))

        time = pick(("", f"{digits(6)}.{digits(2)}", "1"))
        lat = pick(("", f"{digits(4)}.{digits(5)}", "9"))
        lon = pick(("", f"{digits(5)}.{digits(5)}"))
        ns, ew = pick(("N", "S", "X", "")), pick(("E", "W", "Q", ""))
        if rng.random() < 0.5:
            alt = pick(("", "-12.5", digits(5)))
            quality = pick(("0", "1", "6", ""))
            fields = [time, lat, ns, lon, ew, quality, digits(2), "0.9", alt, "M", "36.0", "M"]
            text = "GNGGA," + ",".join([*fields, "", ""])
        else:
            speed, course = pick(("", "0.1", digits(3))), pick(("", digits(3) + ".5"))
            date = pick(("", digits(6)))
            fields = [time, pick(("A", "V", "")), lat, ns, lon, ew, speed, course, date]
            text = "GNRMC," + ",".join([*fields, "", "", "A"])
        return b"$%s*%02X\r\n" % (text.encode(), xor8(text.encode()))

    def read(self, max_bytes=4096):
        self.reads += 1
        if self.reads % 5000 > 1500:  # 3.5 s of silence now and then: the driver re-probes
            return b""
        if self.rng.random() < 0.001:
            raise HalError("framing error")
        data = self._chunk()[:max_bytes]
        self.sent += len(data)
        return data

    def write(self, data):
        if self.rng.random() < 0.01:
            raise HalError("tx fifo")

    @property
    def baudrate(self):
        return self._baud

    def set_baudrate(self, baud):
        if self.rng.random() < 0.05:
            raise HalError("cannot set")
        self._baud = baud


def test_random_bytes_and_frames_never_raise():
    uart = RandomUart(2024)
    drv = NeoM8(uart, Params())
    t, states = 0, set()
    while uart.sent < 120_000:
        t += 1000
        drv.update(t)
        states.add(drv.state)
        for value in (drv.gnss_n, drv.gnss_e, drv.gnss_d, drv.gnss_vn, drv.gnss_ve, drv.gnss_vd):
            assert fx.INT32_MIN <= value <= fx.INT32_MAX
    st_ = drv.stats
    assert st_["uart_errors"] > 0 and st_["nav_pvt"] > 100
    assert st_["drop_bytes"] > 10_000 and st_["frames_nmea"] > 100 and st_["acks"] > 100
    assert states == {"probe", "switch", "verify", "config", "run"}  # every state saw garbage


def test_uart_ring_overrun_at_9600_is_counted_and_survived():
    rig = Rig(ignore_config=True, ttff_s=0.0)
    drv = rig.driver
    assert rig.run_until(lambda: drv.state == "run" and drv.gnss_ok, 10.0) is not None
    rig.run(3.0, driver=False)  # the firmware stalls: 2.5 kB arrive for a 1 kB buffer
    drops = drv.stats["drop_bytes"]
    rig.run(0.002)
    assert rig.link.to_host.overruns > 1000 and drv.stats["rx_overrun"] == 1
    assert rig.run_until(lambda: drv.stats["drop_bytes"] > drops, 2.0) is not None
    assert rig.run_until(lambda: drv.gnss_ok, 3.0) is not None


def test_receiver_tx_buffer_overflows_at_9600_with_20_hz_nav_pvt():
    rig = Rig(params={"gps.baud": 9600, "gps.meas_rate_ms": 50}, ttff_s=0.0, tx_buffer=1024)
    drv = rig.driver
    assert rig.run_until(lambda: drv.gnss_ok, 5.0) is not None
    seq = drv.seq
    rig.run(5.0)
    # 20 Hz x 100 B = 2000 B/s on a 960 B/s line: about half the solutions are lost
    assert rig.device.stats["tx_overflow"] > 40
    assert 40 < drv.seq - seq < 60


# -- the virtual receiver on its own -----------------------------------------------------


def test_device_factory_output_is_the_m8_nmea_set_at_1_hz():
    clock = SimClock()
    link = UartLink(clock, 9600, 9600)
    dev = NeoM8Device(ScriptedTruth.hover(60), link.device, clock, ttff_s=0.0)
    data = bytearray()
    for t in range(1000, 5_000_001, 1000):
        clock.set(t)
        dev.update(t)
        data += link.host.read()
    sentences = NmeaParser().parse_all(bytes(data))
    idents = [s.talker + s.name for s in sentences]
    epoch = ["GNRMC", "GNVTG", "GNGGA", "GNGSA", "GNGSA"] + ["GPGSV"] * 4 + ["GLGSV"] * 3
    assert idents[: len(epoch) + 1] == [*epoch, "GNGLL"] and idents.count("GNGGA") == 4
    rmc = next(s for s in sentences if s.name == "RMC")
    assert len(rmc.fields) == 12 and "navStatus" not in rmc.fields  # NMEA 4.0 style
    for raw in bytes(data).splitlines(keepends=True):
        parsed = NMEAReader.parse(raw.decode())  # pynmeagps accepts every sentence
        assert parsed.msgID in ("RMC", "VTG", "GGA", "GSA", "GSV", "GLL")
    per_epoch = len(data) / 4
    assert 700 < per_epoch < 960  # fits the 9600-baud line, barely (§3.6)
    gga = next(s for s in sentences if s.name == "GGA")
    w = World()
    assert abs(gga.latitude - w.home_lat_deg) * 111_000 < 0.5
    assert abs(gga.longitude - w.home_lon_deg) * 85_000 < 0.5 and gga.fields["numSV"] == 12


def test_device_answers_polls_acks_and_naks():
    clock = SimClock()
    link = UartLink(clock, 115200, 115200)
    dev = NeoM8Device(ScriptedTruth.hover(60), link.device, clock)

    def exchange(frame):
        link.host.write(frame)
        out = b""
        for _ in range(30):
            dev.update(clock.advance(1000))
            out += link.host.read()
        return [UBXReader.parse(m.raw) for m in ubx.UbxParser().parse_all(out)]

    def exchange_raw(frame):
        link.host.write(frame)
        out = b""
        for _ in range(30):
            dev.update(clock.advance(1000))
            out += link.host.read()
        return out

    ident = [m.identity for m in exchange(ubx.poll("CFG-RATE"))]
    assert ident == ["CFG-RATE", "ACK-ACK"]
    reply = exchange(ubx.poll((ubx.CFG, ubx.CFG_PRT), payload=b"\x01"))
    assert [m.identity for m in reply] == ["CFG-PRT", "ACK-ACK"] and reply[0].baudRate == 115200
    assert (reply[0].inUBX, reply[0].inNMEA, reply[0].outUBX, reply[0].outNMEA) == (1, 1, 1, 1)
    assert exchange(ubx.cfg_rate(10))[0].identity == "ACK-NAK"  # measRate below 25 ms
    assert exchange(ubx.cfg_nav5(dyn_model=8))[0].identity == "ACK-ACK" and dev.dyn_model == 8
    bad_nav5 = ubx.encode("CFG-NAV5", mask=1, dynModel=1)
    assert exchange(bad_nav5)[0].identity == "ACK-NAK" and dev.dyn_model == 8
    seven_bits = ubx.cfg_prt_uart(baud=115200, mode=0x000008D0 & ~0xC0 | 0x80)
    assert exchange(seven_bits)[0].identity == "ACK-NAK"
    assert exchange(ubx.frame(ubx.CFG, 0x7F, b"\x00"))[0].identity == "ACK-NAK"
    # the CORPUS ACK-ACK for CFG-PRT and ACK-NAK for CFG-MSG, byte for byte
    assert exchange_raw(ubx.cfg_prt_uart(baud=115200)) == ACK_CFG_PRT
    dev.nak = {"CFG-MSG"}
    assert exchange_raw(ubx.cfg_msg("NAV-PVT", rate=1)) == NAK_CFG_MSG
    version = exchange(ubx.poll("MON-VER"))
    assert version[0].identity == "MON-VER" and version[0].hwVersion.rstrip(b"\0") == b"00080000"


def test_device_nav_pvt_is_truth_through_world_geodetic_with_noise():
    clock = SimClock()
    link = UartLink(clock, 115200, 115200)
    truth = ScriptedTruth.hover(60, down=-5.0)
    dev = NeoM8Device(truth, link.device, clock, ttff_s=0.0, noise_m=0.0, vel_noise_mps=0.0)
    link.host.write(ubx.cfg_msg_ports("NAV-PVT", uart1=1))
    data = b""
    for _ in range(3000):
        dev.update(clock.advance(1000))
        data += link.host.read()
    pvts = [m for m in ubx.UbxParser().parse_all(data) if m.name == "NAV-PVT"]
    lat, lon, alt = World().geodetic(0.0, 0.0, -5.0)
    for m in pvts:
        ref = pyubx(m.raw)
        assert (round(ref.lat * 1e7), round(ref.lon * 1e7)) == (round(lat * 1e7), round(lon * 1e7))
        assert ref.hMSL == round(alt * 1000) and ref.fixType == 3 and ref.gnssFixOk == 1
    assert len(pvts) == 2  # 1 Hz factory rate: epochs at 1 s and 2 s, sent 100 ms later
    assert dev.epoch_us(pvts[0].fields["iTOW"]) == 1_000_000
