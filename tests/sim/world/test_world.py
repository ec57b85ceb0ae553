"""sim_bridge world plumbing: clock, atmosphere and field, scripted truth, I2C bus, UART line."""

import math

import pytest

from firmware_ref.hal import I2cBus, I2cBusStuck, I2cNack, Uart
from protocol.nmea import NmeaParser, build
from sim_bridge.devices.bus import VirtualI2cBus
from sim_bridge.devices.uart import UartLink
from sim_bridge.world.clock import SimClock
from sim_bridge.world.environment import World, rotation_body_to_ned
from sim_bridge.world.truth import ScriptedTruth


def test_clock_only_moves_forward():
    c = SimClock()
    assert c.advance(1000) == 1000 and c.now_us() == 1000
    with pytest.raises(ValueError, match="cannot go back"):
        c.set(999)


def test_isa_atmosphere_matches_the_icao_table():
    w = World()
    assert w.pressure_pa(0.0) == pytest.approx(101325.0)
    assert w.pressure_pa(1000.0) == pytest.approx(89874.6, abs=0.5)  # ICAO standard atmosphere
    assert w.pressure_pa(-100.0) == pytest.approx(102532.0, abs=1.0)
    assert w.temperature_c(1000.0) == pytest.approx(8.5)


def test_magnetic_field_and_geodetic_offsets():
    w = World(field_ut=50.0, inclination_deg=60.0, declination_deg=0.0)
    n, e, d = w.magnetic_field_ned()
    assert (n, e, d) == pytest.approx((25.0, 0.0, 50 * math.sin(math.radians(60))))
    lat, lon, alt = w.geodetic(1000.0, 0.0, -10.0)
    # The length of a degree by the classic series (e.g. the NGA/USGS degree-length
    # formulas): lat 111132.954 − 559.822 cos 2φ + 1.175 cos 4φ, lon 111412.84 cos φ −
    # 93.5 cos 3φ + 0.118 cos 5φ (m, on the ellipsoid; home is 1000 m above it).
    phi = math.radians(w.home_lat_deg)
    deg_lat = 111132.954 - 559.822 * math.cos(2 * phi) + 1.175 * math.cos(4 * phi)
    deg_lon = 111412.84 * math.cos(phi) - 93.5 * math.cos(3 * phi) + 0.118 * math.cos(5 * phi)
    up = 1 + w.home_alt_msl_m / 6.371e6
    assert 1000.0 / (lat - w.home_lat_deg) == pytest.approx(deg_lat * up, rel=2e-5)
    assert lon == w.home_lon_deg and alt == w.home_alt_msl_m + 10.0
    lat, lon, _ = w.geodetic(0.0, 1000.0, 0.0)
    assert 1000.0 / (lon - w.home_lon_deg) == pytest.approx(deg_lon * up, rel=2e-5)


def test_rotation_conventions():
    r = rotation_body_to_ned(0.0, math.radians(10), 0.0)  # nose up
    assert r[2][0] == pytest.approx(-math.sin(math.radians(10)))  # the nose points up (z < 0)
    r = rotation_body_to_ned(math.radians(10), 0.0, math.radians(90))
    for i in range(3):  # orthonormal
        for j in range(3):
            assert sum(r[i][k] * r[j][k] for k in range(3)) == pytest.approx(float(i == j))


def test_scripted_truth_is_physically_consistent():
    truth = ScriptedTruth.survey()
    assert truth.duration_s == 70
    for t_ms in range(0, 70_000, 97):
        s = truth.sample(t_ms * 1000)
        f = s.specific_force_body()
        need = math.dist(s.acc, (0.0, 0.0, 9.80665))
        # a multirotor's thrust is along body z: the accelerometer sees nothing on x and y
        assert abs(f[0]) < 1e-9 and abs(f[1]) < 1e-9 and -f[2] == pytest.approx(need)
    mid = truth.sample(32_500_000)
    assert mid.pos == pytest.approx((10.0, 10.0, -3.0)) and mid.attitude[2] == pytest.approx(
        3 * math.pi / 4
    )


def test_scripted_truth_rates_integrate_to_its_attitude():
    truth = ScriptedTruth.survey()
    dt = 1e-3
    s = truth.sample(14_000_000)
    roll, pitch, yaw = s.attitude
    for k in range(1, 2000):  # 2 s through a deceleration and a turn
        p, q, r = s.rates
        sr, cr, tp, cp = math.sin(roll), math.cos(roll), math.tan(pitch), math.cos(pitch)
        roll += (p + (q * sr + r * cr) * tp) * dt
        pitch += (q * cr - r * sr) * dt
        yaw += (q * sr + r * cr) / cp * dt
        s = truth.sample(14_000_000 + k * 1000)
    assert (roll, pitch) == pytest.approx(s.attitude[:2], abs=2e-3)
    assert math.remainder(yaw - s.attitude[2], 2 * math.pi) == pytest.approx(0, abs=2e-3)


def test_scripted_truth_rejects_bad_waypoints():
    with pytest.raises(ValueError, match="increase"):
        ScriptedTruth([(0, 0, 0, 0, 0), (0, 1, 0, 0, 0)])
    with pytest.raises(ValueError, match="expected"):
        ScriptedTruth([(0, 0, 0)])


class Register:
    address = 0x42

    def i2c_transfer(self, write, read_len, now_us):
        return bytes([now_us & 0xFF]) * read_len


def test_i2c_bus_dispatch_and_faults():
    clock = SimClock(7)
    bus = VirtualI2cBus(clock)
    assert isinstance(bus, I2cBus)
    bus.attach(Register())
    assert bus.transfer(0x42, b"\x01", 2) == b"\x07\x07"
    with pytest.raises(I2cNack, match="0x43"):
        bus.transfer(0x43, b"", 1)
    bus.nack_next()
    with pytest.raises(I2cNack):
        bus.transfer(0x42, b"", 1)
    bus.stick(until_us=100)
    with pytest.raises(I2cBusStuck):
        bus.transfer(0x42, b"", 1)
    clock.set(100)
    assert bus.transfer(0x42, b"", 1) == b"\x64"
    with pytest.raises(ValueError, match="two devices"):
        bus.attach(Register())


def test_uart_timing_at_its_baud_rate():
    clock = SimClock()
    link = UartLink(clock, 9600, 9600)
    assert isinstance(link.host, Uart)
    link.device.write(b"0123456789")  # 10 bytes: 10.42 ms at 9600 8N1
    clock.set(5_000)
    first = link.host.read()
    assert first == b"0123"  # 4 stop bits have passed (4.17 ms)
    clock.set(10_416)
    assert link.host.read() == b"45678"
    assert not link.device.idle()  # the last stop bit is still on the line
    clock.set(10_417)
    assert link.host.read() == b"9" and link.device.idle()


def test_uart_wrong_baud_arrives_as_garbage_and_overrun_is_counted():
    clock = SimClock()
    link = UartLink(clock, host_baud=115200, device_baud=9600, host_buffer=64)
    sentence = build("GN", "GGA", time="120000.00", quality=1, numSV=8)
    link.device.write(sentence)
    clock.set(1_000_000)
    got = link.host.read()
    assert len(got) == len(sentence) and got != sentence
    assert NmeaParser().parse_all(got) == []
    link.host.set_baudrate(9600)
    link.device.write(sentence * 3)
    clock.set(2_000_000)
    assert link.host.read() == (sentence * 3)[:64]
    assert link.to_host.overruns == 3 * len(sentence) - 64
