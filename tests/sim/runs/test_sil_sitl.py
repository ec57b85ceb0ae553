"""``--fc betaflight-sitl`` end to end against a fake SITL on loopback: a thread that
speaks MSP on a TCP port through the virtual F411 and, on UDP, takes the state packets
(decoded with Betaflight's conventions) and answers each with a servo packet in
Betaflight's motor order. The runner paces itself in real time for this mode."""

import contextlib
import multiprocessing
import socket
import struct
import time

from sim_bridge.fc.betaflight_sitl import FDM_FORMAT, SERVO_FORMAT
from sim_bridge.fc.motor_order import thesis_to_betaflight
from sim_bridge.fc.virtual_f411 import F411Config, VirtualF411
from sim_bridge.runs.sil import SilConfig, run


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


# The counterparts run in processes of their own, as SITL and a real FC do: a thread of this
# process would compete for the interpreter with the runner's real-time loop.
_FORK = multiprocessing.get_context("fork")


class FakeSitl:
    """Betaflight SITL's two sides on loopback: MSP on a TCP port through a virtual F411, and
    on UDP the state packets in, one servo packet out for each (Betaflight's motor order)."""

    def __init__(self):
        self.tcp = socket.socket()
        self.tcp.bind(("127.0.0.1", 0))
        self.tcp.listen(1)
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind(("127.0.0.1", 0))
        self.udp.settimeout(0.05)
        self.servo_to = None  # the bridge's servo port, learnt by the test
        self.stop = _FORK.Event()
        self._results = _FORK.Queue()
        self.fdm = self.bad = 0
        self.increasing = False
        self._process = None

    @property
    def ports(self):
        return self.tcp.getsockname()[1], self.udp.getsockname()[1]

    def start(self):
        self._process = _FORK.Process(target=self._run, daemon=True)
        self._process.start()

    def join(self, timeout):
        self.fdm, self.bad, self.increasing = self._results.get(timeout=timeout)
        self._process.join(timeout)

    def _run(self):
        conn, _ = self.tcp.accept()
        fc = VirtualF411(_SocketUart(conn), config=F411Config(boot_grace_s=0.0), seed=3)
        fdm = bad = 0
        last, increasing = -1.0, True
        while not self.stop.is_set():
            try:
                data, _ = self.udp.recvfrom(2048)
            except TimeoutError:
                continue
            if len(data) != 144:
                bad += 1
                continue
            v = struct.unpack(FDM_FORMAT, data)
            fdm += 1
            increasing &= v[0] > last
            last = v[0]
            acc, gyro = v[4:7], v[1:4]
            f_frd = (-acc[0], acc[1], acc[2])  # the packet carries the negated specific force
            rates = (gyro[0], gyro[1], -gyro[2])  # (p, q, -r) on the wire
            pwm = fc.step(round(v[0] * 1e6), rates, f_frd, (8.0, 2.0, 0.0))
            self.udp.sendto(struct.pack(SERVO_FORMAT, *thesis_to_betaflight(pwm)), self.servo_to)
        conn.close()
        self._results.put((fdm, bad, increasing))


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
    try:
        r = run(SilConfig(scenario="hover", sensors="chips", fc="betaflight-sitl", seed=1,
                          duration_s=6.0, sitl_ports={"fdm_port": fdm_port, "msp_port": msp_port,
                                                       "servo_port": servo_port}))  # fmt: skip
    finally:
        sitl.stop.set()
        sitl.join(10)
    m = r.metrics
    assert sitl.fdm > 0 and sitl.bad == 0 and sitl.increasing  # 144 bytes each, in time order
    assert m["sitl_reply_fraction"] > 0  # the servo packets came back
    # (how closely the packets keep to real time, Δsim/Δwall, is bench/sitl_pacing.py's)
    names = [name for _, name in r.mode_changes]
    assert names[:3] == ["DISARMED", "ARMED", "TAKEOFF"]  # armed over MSP on TCP, took off
    assert r.series["z"][-1] < -0.5 and not m["crashed"]  # in the air, climbing to 2 m


class BenchFc:
    """A virtual F411 on a desk: MSP over a local TCP server, its IMU level and still, its
    1 kHz loop on the wall clock."""

    def __init__(self):
        self.tcp = socket.socket()
        self.tcp.bind(("127.0.0.1", 0))
        self.tcp.listen(1)
        self.stop = _FORK.Event()
        self._armed = _FORK.Value("b", 0)
        self._process = None

    @property
    def armed_seen(self) -> bool:
        return bool(self._armed.value)

    def start(self):
        self._process = _FORK.Process(target=self._run, daemon=True)
        self._process.start()

    def join(self, timeout):
        self._process.join(timeout)

    def _run(self):
        conn, _ = self.tcp.accept()
        fc = VirtualF411(_SocketUart(conn), config=F411Config(boot_grace_s=0.0), seed=4)
        t0 = time.perf_counter()
        k = 0
        while not self.stop.is_set():
            now = time.perf_counter() - t0
            while k * 1e-3 <= now:
                fc.step(k * 1000, (0.0, 0.0, 0.0), (0.0, 0.0, -9.80665), (8.0, 1.0, 0.0))
                if fc.armed:
                    self._armed.value = 1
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
        bench.join(10)
    assert bench.armed_seen
    assert [name for _, name in r.mode_changes][:3] == ["DISARMED", "ARMED", "TAKEOFF"]
    # the plant's motors follow what the FC reports it drives (its IMU on the desk does not
    # move with the plant: a bench run, not a flight)
    assert r.series["m1"].max() > 0.05
    assert r.metrics["ticks_paced"] > 1000  # a real-time run: its ticks were paced
