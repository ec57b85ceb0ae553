"""``--fc betaflight-sitl`` end to end against a fake SITL on loopback, in a process of its
own, modelled on stock SITL (master @ 301d01a, ``src/platform/SIMULATOR/sitl.c``): MSP on a
TCP port through the virtual F411 answering as SITL does (master's MSP, a 256 LSB/g
accelerometer, 0 V from no battery sensor), the state packets in on UDP (decoded with
Betaflight's conventions) and one servo packet out for each, in Betaflight's motor order.
Its clock is SITL's: every packet with 0 < Δsim < 20 ms sets the rate to Δsim/Δwall of its
arrival against the previous one's, and the FC's time advances by wall time × that rate, so
a bridge that bunched packets would run it fast. A second TCP port answers MSP_SET_RTC and
MSP_RTC from that clock, as SITL's UART2 with ``msp_uart_2 = UART2``."""

import contextlib
import multiprocessing
import select
import socket
import struct
import time

from protocol import msp
from sim_bridge.fc.betaflight_sitl import FDM_FORMAT, MSP_RTC, MSP_SET_RTC, SERVO_FORMAT
from sim_bridge.fc.motor_order import thesis_to_betaflight
from sim_bridge.fc.virtual_f411 import BUILDS, F411Config, VirtualF411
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


class SitlClock:
    """SITL's ``micros64()``: wall time × ``simRate``, the rate set from each state packet."""

    def __init__(self) -> None:
        self.rate = 1.0
        self.fc_s = 0.0
        self._wall = time.monotonic()
        self._last: tuple[float, float] | None = None  # (sim s, wall s) of the last packet

    def now(self) -> float:
        wall = time.monotonic()
        self.fc_s += (wall - self._wall) * self.rate
        self._wall = wall
        return self.fc_s

    def packet(self, t_sim: float) -> None:
        wall = time.monotonic()
        self.now()
        if self._last is None or wall - self._last[1] > 0.5:  # sitl.c: a 500 ms timeout
            self._last = (t_sim, wall)
            return
        d_sim = t_sim - self._last[0]
        if d_sim < 0:
            return  # sitl.c drops an old packet
        if 0 < d_sim < 0.02:
            self.rate = d_sim / (wall - self._last[1])
        self._last = (t_sim, wall)


class FakeSitl:
    """Betaflight SITL's sides on loopback (module docstring)."""

    def __init__(self):
        self.tcp = socket.socket()
        self.tcp.bind(("127.0.0.1", 0))
        self.tcp.listen(2)
        self.probe = socket.socket()
        self.probe.bind(("127.0.0.1", 0))
        self.probe.listen(1)
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind(("127.0.0.1", 0))
        self.udp.settimeout(0.05)
        self.servo_to = None  # the bridge's servo port, learnt by the test
        self.stop = _FORK.Event()
        self._results = _FORK.Queue()
        self.fdm = self.bad = self.rtc_answers = 0
        self.increasing = False
        self._process = None

    @property
    def ports(self):
        return self.tcp.getsockname()[1], self.udp.getsockname()[1], self.probe.getsockname()[1]

    def start(self):
        self._process = _FORK.Process(target=self._run, daemon=True)
        self._process.start()

    def join(self, timeout):
        self.fdm, self.bad, self.increasing, self.rtc_answers = self._results.get(timeout=timeout)
        self._process.join(timeout)

    def _run(self):
        conn, _ = self.tcp.accept()
        config = F411Config(boot_grace_s=0.0, **BUILDS["master-sitl"])
        fc = VirtualF411(_SocketUart(conn), config=config, seed=3)
        clock = SitlClock()
        probe, rtc = None, RtcPort()
        fdm = bad = 0
        last, increasing = -1.0, True
        while not self.stop.is_set():
            if select.select([self.tcp], [], [], 0)[0]:
                # SITL's TCP UART serves its newest client: the runner identifies SITL over a
                # short connection of its own (MSP_API_VERSION) before the firmware's link
                conn.close()
                conn, _ = self.tcp.accept()
                fc.uart = _SocketUart(conn)
            if probe is None and select.select([self.probe], [], [], 0)[0]:
                probe, _ = self.probe.accept()
                probe.setblocking(False)
            if probe is not None:
                rtc.serve(probe, clock.now())
            try:
                data, _ = self.udp.recvfrom(2048)
            except TimeoutError:
                if fdm == 0:  # SITL answers MSP before the plant's first packet too
                    fc.step(round(clock.now() * 1e6), (0.0, 0.0, 0.0), (0.0, 0.0, -9.80665),
                            (0.0, 0.0, 0.0))  # fmt: skip
                continue
            if len(data) != 144:
                bad += 1
                continue
            v = struct.unpack(FDM_FORMAT, data)
            fdm += 1
            increasing &= v[0] > last
            last = v[0]
            clock.packet(v[0])
            acc, gyro = v[4:7], v[1:4]
            f_frd = (-acc[0], acc[1], acc[2])  # the packet carries the negated specific force
            rates = (gyro[0], gyro[1], -gyro[2])  # (p, q, -r) on the wire
            pwm = fc.step(round(clock.now() * 1e6), rates, f_frd, (0.0, 0.0, 0.0))
            self.udp.sendto(struct.pack(SERVO_FORMAT, *thesis_to_betaflight(pwm)), self.servo_to)
        conn.close()
        self._results.put((fdm, bad, increasing, rtc.answers))


class RtcPort:
    """MSP_SET_RTC and MSP_RTC as Betaflight answers them: the real-time clock, once set, is
    an offset on the FC's millis() (``common/time.c``); unset, MSP_RTC's reply is empty."""

    def __init__(self) -> None:
        self.parser = msp.MspParser.for_flight_controller()
        self.offset_ms: int | None = None
        self.answers = 0

    def serve(self, sock, fc_s: float) -> None:
        try:
            data = sock.recv(4096)
        except BlockingIOError:
            return
        now_ms = round(fc_s * 1000)
        for f in self.parser.feed(data):
            if f.cmd == MSP_SET_RTC:
                secs, millis = struct.unpack_from("<IH", bytes(f.payload))
                self.offset_ms = secs * 1000 + millis - now_ms
                sock.sendall(msp.encode_response(MSP_SET_RTC))
            elif f.cmd == MSP_RTC:
                payload = b""
                if self.offset_ms is not None:
                    t = time.gmtime((self.offset_ms + now_ms) // 1000)
                    ms = (self.offset_ms + now_ms) % 1000
                    payload = struct.pack("<HBBBBBH", t.tm_year, t.tm_mon, t.tm_mday,
                                          t.tm_hour, t.tm_min, t.tm_sec, ms)  # fmt: skip
                sock.sendall(msp.encode_response(MSP_RTC, payload))
                self.answers += 1


def _free_udp_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_runner_flies_a_fake_betaflight_sitl_in_real_time():
    sitl = FakeSitl()
    msp_port, fdm_port, probe_port = sitl.ports
    servo_port = _free_udp_port()
    sitl.servo_to = ("127.0.0.1", servo_port)
    sitl.start()
    try:
        r = run(SilConfig(scenario="hover", sensors="chips", fc="betaflight-sitl", seed=1,
                          duration_s=8.0, sitl_ports={"fdm_port": fdm_port, "msp_port": msp_port,
                                                       "servo_port": servo_port,
                                                       "probe_port": probe_port,
                                                       "warmup_s": 0.0}))  # fmt: skip
    finally:
        sitl.stop.set()
        sitl.join(10)
    m = r.metrics
    assert sitl.fdm > 0 and sitl.bad == 0 and sitl.increasing  # 144 bytes each, in time order
    assert m["sitl_reply_fraction"] > 0  # the servo packets came back
    # SITL's own clock was read on its second MSP port (how close it keeps to sim time under
    # a given load is bench/sitl_pacing.py's and docs/betaflight-sitl.md's measurement)
    assert sitl.rtc_answers > 10 and m["fc_clock_ratio_p50"] > 0
    names = [name for _, name in r.mode_changes]
    # armed although the FC reports 0 V (no sensor) and sends 256 LSB/g (learned at rest)
    assert names[:3] == ["DISARMED", "ARMED", "TAKEOFF"]
    assert r.failure is None and m["airborne"] and not m["crashed"]


class BenchFc:
    """A virtual F411 on a desk: MSP over a local TCP server, its IMU level and still, its
    1 kHz loop on the wall clock."""

    def __init__(self, boot_grace_s: float = 0.0):
        self.tcp = socket.socket()
        self.tcp.bind(("127.0.0.1", 0))
        self.tcp.listen(1)
        self.boot_grace_s = boot_grace_s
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
        config = F411Config(boot_grace_s=self.boot_grace_s)
        fc = VirtualF411(_SocketUart(conn), config=config, seed=4)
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


def test_an_external_fc_that_never_arms_fails_the_run_and_says_why(capsys):
    from sim_bridge import cli

    bench = BenchFc(boot_grace_s=3600.0)  # Betaflight's BOOTGRACE that never ends
    bench.start()
    port = bench.tcp.getsockname()[1]
    try:
        code = cli.main(["sil", "hover", "--fc", f"msp:socket://127.0.0.1:{port}",
                         "--duration", "4", "--no-plot"])  # fmt: skip
    finally:
        bench.stop.set()
        bench.join(10)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and not bench.armed_seen
    assert err == ["corequad-sim: error: the flight controller never armed: arming disabled by "
                   "BOOT_GRACE_TIME"]  # fmt: skip
