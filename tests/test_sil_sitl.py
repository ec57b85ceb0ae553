"""``--fc betaflight-sitl`` end to end against a fake SITL on loopback: a thread that
speaks MSP on a TCP port through the virtual F411 and, on UDP, takes the state packets
(decoded with Betaflight's conventions) and answers each with a servo packet in
Betaflight's motor order. The runner paces itself in real time for this mode."""

import contextlib
import socket
import struct
import threading
import time

from sim_bridge.betaflight import FDM_FORMAT, SERVO_FORMAT, thesis_to_betaflight
from sim_bridge.flight_controller import F411Config, VirtualF411
from sim_bridge.sil import SilConfig, run


class _SocketUart:
    def __init__(self, conn):
        self.conn = conn
        conn.setblocking(False)

    def read(self, max_bytes=4096):
        try:
            return self.conn.recv(max_bytes)
        except BlockingIOError:
            return b""

    def write(self, data):
        with contextlib.suppress(OSError):  # the runner closed its end: the flight is over
            self.conn.sendall(data)

    @property
    def baudrate(self):
        return 115200

    def set_baudrate(self, baud):
        pass


class FakeSitl(threading.Thread):
    def __init__(self):
        super().__init__(daemon=True)
        self.tcp = socket.socket()
        self.tcp.bind(("127.0.0.1", 0))
        self.tcp.listen(1)
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind(("127.0.0.1", 0))
        self.udp.settimeout(0.05)
        self.servo_to = None  # the bridge's servo port, learnt by the test
        self.stop = threading.Event()
        self.fdm = 0
        self.bad = 0
        self.stamps = []

    @property
    def ports(self):
        return self.tcp.getsockname()[1], self.udp.getsockname()[1]

    def run(self):
        conn, _ = self.tcp.accept()
        fc = VirtualF411(_SocketUart(conn), config=F411Config(boot_grace_s=0.0), seed=3)
        while not self.stop.is_set():
            try:
                data, _ = self.udp.recvfrom(2048)
            except TimeoutError:
                continue
            if len(data) != 144:
                self.bad += 1
                continue
            v = struct.unpack(FDM_FORMAT, data)
            self.fdm += 1
            self.stamps.append(v[0])
            acc, gyro = v[4:7], v[1:4]
            f_frd = (-acc[0], acc[1], acc[2])  # the packet carries the negated specific force
            rates = (gyro[0], gyro[1], -gyro[2])  # (p, q, -r) on the wire
            pwm = fc.step(round(v[0] * 1e6), rates, f_frd, (8.0, 2.0, 0.0))
            self.udp.sendto(struct.pack(SERVO_FORMAT, *thesis_to_betaflight(pwm)), self.servo_to)
        conn.close()


def _free_udp_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_runner_flies_a_fake_betaflight_sitl_in_real_time():
    sitl = FakeSitl()
    msp_port, fdm_port = sitl.ports
    servo_port = _free_udp_port()
    sitl.servo_to = ("127.0.0.1", servo_port)
    sitl.start()
    t0 = time.perf_counter()
    try:
        r = run(SilConfig(scenario="hover", sensors="chips", fc="betaflight-sitl", seed=1,
                          duration_s=6.0, sitl_ports={"fdm_port": fdm_port, "msp_port": msp_port,
                                                       "servo_port": servo_port,
                                                       # the fake SITL is a thread of this
                                                       # process: a spinning wait would hold
                                                       # the GIL it needs
                                                       "spin_s": 0.0}))  # fmt: skip
    finally:
        sitl.stop.set()
        sitl.join(2)
    wall = time.perf_counter() - t0
    m = r.metrics
    assert wall > 5.5  # real time, not lockstep
    assert sitl.fdm > 3000 and sitl.bad == 0  # paced packets, 144 bytes each
    assert all(b > a for a, b in zip(sitl.stamps, sitl.stamps[1:], strict=False))
    assert m["sitl_reply_fraction"] > 0.5
    assert 0.5 < m["sitl_clock_ratio_mean"] <= 1.05  # Δsim/Δwall: never faster than real time
    names = [name for _, name in r.mode_changes]
    assert names[:3] == ["DISARMED", "ARMED", "TAKEOFF"]  # armed over MSP on TCP, took off
    assert r.series["z"][-1] < -0.5 and not m["crashed"]  # in the air, climbing to 2 m


class BenchFc(threading.Thread):
    """A virtual F411 on a desk: MSP over a local TCP server, its IMU level and still."""

    def __init__(self):
        super().__init__(daemon=True)
        self.tcp = socket.socket()
        self.tcp.bind(("127.0.0.1", 0))
        self.tcp.listen(1)
        self.stop = threading.Event()
        self.fc = None
        self.armed_seen = False

    def run(self):
        conn, _ = self.tcp.accept()
        self.fc = VirtualF411(_SocketUart(conn), config=F411Config(boot_grace_s=0.0), seed=4)
        t0 = time.perf_counter()
        k = 0
        while not self.stop.is_set():
            now = time.perf_counter() - t0
            while k * 1e-3 <= now:
                self.fc.step(k * 1000, (0.0, 0.0, 0.0), (0.0, 0.0, -9.80665), (8.0, 1.0, 0.0))
                self.armed_seen |= self.fc.armed
                k += 1
            time.sleep(0.0005)
        conn.close()


def test_an_external_fc_over_msp_is_identified_armed_and_drives_the_motors():
    bench = BenchFc()
    bench.start()
    port = bench.tcp.getsockname()[1]
    try:
        r = run(SilConfig(scenario="hover", sensors="chips", fc=f"msp:socket://127.0.0.1:{port}",
                          seed=1, duration_s=6.0))  # fmt: skip
    finally:
        bench.stop.set()
        bench.join(2)
    assert bench.armed_seen
    assert [name for _, name in r.mode_changes][:3] == ["DISARMED", "ARMED", "TAKEOFF"]
    # the plant's motors follow what the FC reports it drives (its IMU on the desk does not
    # move with the plant: a bench run, not a flight)
    assert r.series["m1"].max() > 0.05
    assert r.metrics["ticks_paced"] > 1000 and r.metrics["realtime_factor"] <= 1.05
