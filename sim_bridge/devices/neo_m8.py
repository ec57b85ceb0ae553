"""A virtual u-blox NEO-M8 GNSS receiver on a simulated UART, from the chip's side.

What it does, from the receiver's documentation (``/work/shared/reference/sensors.md`` §3,
§4) rather than from the driver:

- Power-on state (§3.6): UART1 at 9600 baud 8N1, input UBX + NMEA + RTCM2 (0x0007), output
  UBX + NMEA (0x0003); one navigation solution a second (CFG-RATE 1000 ms, navRate 1, GPS
  time); the factory NMEA set RMC, VTG, GGA, GSA, GSV, GLL at rate 1 on UART1, NMEA 4.0
  style as every M8 capture in CORPUS (RMC with 12 fields, GSA 17, no GSV signalId; §4.3)
  with the GN talker for the combined GPS + GLONASS solution, one GNGSA per constellation,
  GPGSV and GLGSV per system, GGA's numSV capped at 12. A factory epoch is about 750 bytes
  here (760 in the BN-880 capture of CORPUS): 0.8 s of the 9600-baud line.
- It reads what the host sends through ``protocol.ubx``'s parser; bytes the host sent at
  another rate arrive garbled (``UartLink``) and are dropped by the parser. Every CFG message
  is answered with ACK-ACK, or ACK-NAK for a request it refuses; a poll (CFG-PRT with 1 byte,
  CFG-MSG with 2, CFG-RATE / CFG-NAV5 / NAV-PVT / MON-VER empty) is answered with the message,
  then the ACK for CFG polls, as u-blox receivers do.
- CFG-PRT (UART1): protocol masks and rate. The ACK leaves at the old rate, then the port
  changes once its transmitter is idle (``ack_baud_change=True``); with
  ``ack_baud_change=False`` it changes at once and sends no ACK (the other behaviour public
  drivers allow for: PX4 expects no ACK after a rate change). Refused (NAK): a port id
  above 4, a character format other than 8N1 (the simulated line models only 8N1), a rate
  outside ``SUPPORTED_BAUDS``.
  CFG-MSG: the 3-byte form sets the rate on the current port (UART1), the 8-byte form the
  six per-port rates (only UART1's matters here). CFG-RATE: refused for measRate below
  ``min_meas_ms`` (a modelling choice, default 25 ms), navRate 0, or timeRef above 4.
  CFG-NAV5: the masked fields are stored; a dynModel outside ``protocol.ubx.DYN_MODELS`` or
  a fixMode outside 1..3 is refused. CFG-CFG and the other M8 CFG messages are accepted
  without effect; generation-9 CFG-VALSET/VALGET/VALDEL and unknown ids are refused.
- Solutions at every measurement epoch (multiples of measRate in GPS time; simulation time
  0 is ``utc_start``), every navRate-th one output: NAV-PVT and the NMEA sentences at their
  configured rates, sent ``delay_ms`` after the epoch they describe (thesis table 4.1: GPS
  delay 100 ms). Position noise is white Gaussian on north, east and down with σ = half the
  thesis's noise amplitude (0.15 m = 2σ, §4.2.2), velocity noise likewise (amplitude
  ``vel_noise_mps``, a chosen value: the thesis gives none). The noisy NED position becomes
  geodetic through ``World.geodetic``. NAV-PVT reports hAcc = vAcc = the noise amplitude.
- No fix before ``ttff_s`` after power-on (fixType 0, gnssFixOK 0, zero position, the NMEA
  no-fix forms); during a ``drop_out`` window no fix (fixType 0, fewer satellites, the last
  position repeated, as receivers keep reporting a stale one); during a ``mute`` window
  nothing at all is sent.
- Transmit buffer: output that does not fit the ``tx_buffer`` bytes still waiting for the
  line is dropped and counted (``stats["tx_overflow"]``), and, with NMEA output on, the next
  epoch carries ``$GNTXT,01,01,00,txbuf alloc`` as the M8 reports it (§4 CORPUS). The buffer
  size is a modelling choice; at 9600 baud a 10 Hz NAV-PVT stream (1000 B/s) overflows it.

Fault hooks for tests: ``drop_acks`` (swallow that many of the next ACK/NAK replies: the
first ACK lost), ``ignore_config`` (a receiver stuck at NMEA: every input ignored),
``nak`` (message names always refused), ``drop_out()``, ``mute()``, ``power_cycle()``
(back to factory settings and a new time to first fix). Deterministic for a given seed and
call sequence.
"""

from __future__ import annotations

import datetime as dt
import math
import random
from collections import Counter, deque
from collections.abc import Iterable

from protocol import nmea, ubx
from sim_bridge.devices.uart import DeviceUart
from sim_bridge.world.clock import SimClock
from sim_bridge.world.truth import Truth

__all__ = ["FACTORY_BAUD", "SUPPORTED_BAUDS", "NeoM8Device"]

FACTORY_BAUD = 9600
SUPPORTED_BAUDS = (4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600)
FACTORY_IN = ubx.PROTO_UBX | ubx.PROTO_NMEA | ubx.PROTO_RTCM
FACTORY_OUT = ubx.PROTO_UBX | ubx.PROTO_NMEA
_NMEA_ORDER = ("RMC", "VTG", "GGA", "GSA", "GSV", "GLL")  # in an M8 epoch (CORPUS)
_NMEA_KEYS = {name: ubx.MESSAGE_IDS[f"NMEA-{name}"] for name in _NMEA_ORDER}
_NAV_PVT_KEY = ubx.MESSAGE_IDS["NAV-PVT"]
_RATE_FIELDS = ("rateDDC", "rateUART1", "rateUART2", "rateUSB", "rateSPI", "reserved")
_UART1_SLOT = 1  # CFG-MSG 8-byte rates: DDC, UART1, UART2, USB, SPI, reserved
_GEN9_ONLY = frozenset({"CFG-VALSET", "CFG-VALGET", "CFG-VALDEL"})
_GPS_EPOCH = dt.datetime(1980, 1, 6, tzinfo=dt.timezone.utc)
_WEEK_MS = 604_800_000
_MPS_PER_KNOT = 1852.0 / 3600.0

# A sky: (svid, elevation °, azimuth °, C/N0 dBHz); GPS PRNs and GLONASS slots 65..96.
_GPS_SKY = (
    (2, 64, 47, 41),
    (5, 38, 301, 37),
    (6, 22, 95, 33),
    (9, 55, 198, 40),
    (12, 17, 150, 30),
    (15, 71, 262, 43),
    (18, 33, 12, 35),
    (21, 49, 330, 39),
    (24, 28, 237, 34),
    (26, 9, 71, 24),
    (29, 12, 178, 27),
    (30, 6, 284, 21),
    (31, 4, 120, None),
)
_GLO_SKY = (
    (65, 42, 88, 36),
    (66, 59, 170, 39),
    (72, 25, 290, 31),
    (73, 61, 20, 40),
    (74, 30, 315, 33),
    (80, 14, 205, 26),
    (81, 8, 140, 22),
    (87, 3, 60, None),
    (88, 19, 250, 28),
    (95, 11, 355, 23),
)
_USED_ORDER = tuple(s[0] for s in sorted(_GPS_SKY + _GLO_SKY, key=lambda s: -s[1]))

_MON_VER = dict(
    swVersion="ROM CORE 3.01 (107888)",
    hwVersion="00080000",
    extension=("FWVER=SPG 3.01", "PROTVER=18.00", "GPS;GLO;GAL;BDS", "SBAS;IMES;QZSS"),
)  # as a NEO-M8 FW3 reports itself (sensors.md §3.4, CORPUS)


class NeoM8Device:
    """The receiver: ``update(now_us)`` every simulation tick (see the module docstring).

    ``truth`` gives position and velocity, ``uart`` is the chip end of a
    ``sim_bridge.devices.uart.UartLink`` (its current rate is the power-on rate unless
    ``baud`` is given), ``clock`` the simulation clock.
    """

    def __init__(
        self,
        truth: Truth,
        uart: DeviceUart,
        clock: SimClock,
        *,
        seed: int = 0,
        baud: int | None = None,
        ttff_s: float = 1.0,
        noise_m: float = 0.15,
        vel_noise_mps: float = 0.1,
        delay_ms: int = 100,
        num_sv: int = 14,
        geoid_sep_m: float = 36.0,
        utc_start: dt.datetime = dt.datetime(2024, 6, 1, 12, 0, 0, tzinfo=dt.timezone.utc),
        leap_seconds: int = 18,
        tx_buffer: int = 4096,
        min_meas_ms: int = 25,
        ack_baud_change: bool = True,
        drop_acks: int = 0,
        ignore_config: bool = False,
        nak: Iterable[str] = (),
    ) -> None:
        if baud is not None:
            uart.set_baudrate(baud)
        if not 0 < delay_ms <= 10_000 or ttff_s < 0 or noise_m < 0 or vel_noise_mps < 0:
            raise ValueError(
                f"NEO-M8 device: bad delay_ms {delay_ms!r}, ttff_s {ttff_s!r} "
                f"or noise {noise_m!r}/{vel_noise_mps!r}"
            )
        self.truth = truth
        self.uart = uart
        self.clock = clock
        self.noise_m = noise_m
        self.vel_noise_mps = vel_noise_mps
        self.delay_us = delay_ms * 1000
        self.ttff_us = round(ttff_s * 1e6)
        self.num_sv = num_sv
        self.geoid_sep_m = geoid_sep_m
        self.utc_start = utc_start
        self.tx_buffer = tx_buffer
        self.min_meas_ms = min_meas_ms
        self.ack_baud_change = ack_baud_change
        self.drop_acks = drop_acks
        self.ignore_config = ignore_config
        self.nak = set(nak)
        self.stats: Counter[str] = Counter()
        self._rng = random.Random(seed)
        self._gps_start_ms = (utc_start - _GPS_EPOCH) // dt.timedelta(milliseconds=1) + (
            leap_seconds * 1000
        )
        self._dropouts: list[tuple[int, int, int]] = []
        self._mutes: list[tuple[int, int]] = []
        self._factory(clock.now_us())

    # -- configuration state ---------------------------------------------------------------

    def _factory(self, now: int) -> None:
        """Factory defaults (power-on without a saved configuration); the rate is set by
        the caller."""
        self.in_proto = FACTORY_IN
        self.out_proto = FACTORY_OUT
        self.ports: dict[int, dict] = {}
        self.rates: dict[tuple[int, int], list[int]] = {
            key: [1, 1, 1, 1, 1, 0] for key in _NMEA_KEYS.values()
        }
        self.meas_rate_ms = 1000
        self.nav_rate = 1
        self.time_ref = ubx.TIME_REF_GPS
        self.nav5: dict[str, int] = {"dynModel": 0, "fixMode": 3}
        self.power_on_us = now
        self._parser = ubx.UbxParser()
        self._pending_baud: int | None = None
        self._queue: deque[tuple[int, bool, bytes]] = deque()  # (due, is_ubx, frame)
        self._tx_free_us = float(now)
        self._txbuf_error = False
        self._measurements = 0
        self._solutions = 0
        self._last_position: tuple[float, float, float] | None = None
        self._last_pvt: bytes | None = None
        self._align(now)

    @property
    def baud(self) -> int:
        return self.uart.baudrate

    @property
    def dyn_model(self) -> int:
        return self.nav5["dynModel"]

    def msg_rate(self, name: str) -> int:
        """The UART1 output rate of a message (``"NAV-PVT"``, ``"NMEA-GGA"``)."""
        return self.rates.get(ubx.message_key(name), [0] * 6)[_UART1_SLOT]

    def epoch_us(self, itow_ms: int) -> int:
        """The simulation time of the epoch a NAV-PVT with this ``iTOW`` describes (within
        the week of ``utc_start``)."""
        start_itow = self._gps_start_ms % _WEEK_MS
        return ((itow_ms - start_itow) % _WEEK_MS) * 1000

    # -- fault hooks -----------------------------------------------------------------------

    def drop_out(self, start_us: int, end_us: int, num_sv: int = 3) -> None:
        """No fix in [start_us, end_us), with ``num_sv`` satellites used."""
        self._dropouts.append((start_us, end_us, num_sv))

    def mute(self, start_us: int, end_us: int) -> None:
        """Send nothing in [start_us, end_us) (a loose connector, a brown-out)."""
        self._mutes.append((start_us, end_us))

    def power_cycle(self, now_us: int | None = None) -> None:
        """Power off and on: factory settings again (9600 baud, NMEA at 1 Hz), a new time to
        first fix from now. Bytes already on the line still arrive."""
        self.uart.set_baudrate(FACTORY_BAUD)
        self._factory(self.clock.now_us() if now_us is None else now_us)

    # -- the tick --------------------------------------------------------------------------

    def update(self, now_us: int | None = None) -> None:
        """Handle the host's bytes, change rate when due, compute and send solutions."""
        now = self.clock.now_us() if now_us is None else now_us
        data = self.uart.read()
        if data:
            for msg in self._parser.feed(data):
                self._on_input(msg, now)
        if self._pending_baud is not None and self.uart.idle():
            self.uart.set_baudrate(self._pending_baud)
            self._pending_baud = None
            self._tx_free_us = float(now)
        while now >= self._next_meas_us:
            self._measure(self._next_meas_us)
        queue = self._queue
        while queue and queue[0][0] <= now and self._pending_baud is None:
            _, is_ubx, frame = queue.popleft()
            self._transmit(frame, is_ubx, now)

    def _transmit(self, frame: bytes, is_ubx: bool, now: int) -> None:
        if not self.out_proto & (ubx.PROTO_UBX if is_ubx else ubx.PROTO_NMEA):
            return
        for start, end in self._mutes:
            if start <= now < end:
                return
        byte_us = 10e6 / self.uart.baudrate
        backlog = max(0.0, self._tx_free_us - now) / byte_us
        if backlog + len(frame) > self.tx_buffer:
            self.stats["tx_overflow"] += 1
            self._txbuf_error = True
            return
        self.uart.write(frame)
        self._tx_free_us = max(float(now), self._tx_free_us) + len(frame) * byte_us
        self.stats["bytes_out"] += len(frame)

    # -- input -----------------------------------------------------------------------------

    def _on_input(self, msg, now: int) -> None:
        self.stats["rx_frames"] += 1
        if self.ignore_config or not self.in_proto & ubx.PROTO_UBX:
            self.stats["rx_ignored"] += 1
            return
        name = msg.name
        if msg.msg_class == ubx.CFG:
            self._configure(msg, now)
        elif name == "NAV-PVT" and msg.is_poll:
            if self._last_pvt is not None:
                self._transmit(self._last_pvt, True, now)
        elif name == "MON-VER" and msg.is_poll:
            self._transmit(ubx.encode("MON-VER", **_MON_VER), True, now)

    def _reply(self, msg, ok: bool, now: int) -> None:
        if self.drop_acks > 0:
            self.drop_acks -= 1
            self.stats["acks_dropped"] += 1
            return
        self.stats["acks" if ok else "naks"] += 1
        reply = "ACK-ACK" if ok else "ACK-NAK"
        self._transmit(ubx.encode(reply, clsID=msg.msg_class, msgID=msg.msg_id), True, now)

    def _configure(self, msg, now: int) -> None:
        name = msg.name
        f = msg.fields
        n = len(msg.payload)
        if name in self.nak or name in _GEN9_ONLY or name.startswith("UBX-"):
            self._reply(msg, False, now)
        elif name == "CFG-PRT":
            self._cfg_prt(msg, now)
        elif name == "CFG-MSG":
            key = (f["msgClass"], f["msgID"])
            slots = self.rates.setdefault(key, [0] * 6)
            if n == 2:
                rates = dict(zip(_RATE_FIELDS, slots, strict=True))
                poll = ubx.encode("CFG-MSG", msgClass=key[0], msgID=key[1], **rates)
                self._transmit(poll, True, now)
            elif n == 3:
                slots[_UART1_SLOT] = f["rate"]
            else:
                slots[:] = [f[field] for field in _RATE_FIELDS]
            self._reply(msg, True, now)
        elif name == "CFG-RATE":
            if n == 0:
                rate = dict(measRate=self.meas_rate_ms, navRate=self.nav_rate)
                self._transmit(ubx.encode("CFG-RATE", timeRef=self.time_ref, **rate), True, now)
                self._reply(msg, True, now)
            elif f["measRate"] < self.min_meas_ms or f["navRate"] == 0 or f["timeRef"] > 4:
                self._reply(msg, False, now)
            else:
                self.meas_rate_ms, self.nav_rate = f["measRate"], f["navRate"]
                self.time_ref = f["timeRef"]
                self._align(now)
                self._reply(msg, True, now)
        elif name == "CFG-NAV5":
            if n == 0:
                self._transmit(ubx.encode("CFG-NAV5", mask=0xFFFF, **self.nav5), True, now)
                self._reply(msg, True, now)
                return
            bits = ubx.split_bits("CFG-NAV5", "mask", f["mask"])
            if (bits["dyn"] and f["dynModel"] not in ubx.DYN_MODELS) or (
                bits["posFixMode"] and f["fixMode"] not in (1, 2, 3)
            ):
                self._reply(msg, False, now)
                return
            if bits["dyn"]:
                self.nav5["dynModel"] = f["dynModel"]
            if bits["posFixMode"]:
                self.nav5["fixMode"] = f["fixMode"]
            self._reply(msg, True, now)
        else:  # CFG-CFG and the rest: accepted, not modelled
            self._reply(msg, True, now)

    def _cfg_prt(self, msg, now: int) -> None:
        f = msg.fields
        port = f["portID"]
        if len(msg.payload) == 1:
            if port > 4:
                self._reply(msg, False, now)
                return
            self._transmit(ubx.encode("CFG-PRT", **self._port_fields(port)), True, now)
            self._reply(msg, True, now)
            return
        if port > 4:
            self._reply(msg, False, now)
            return
        if port != ubx.PORT_UART1:
            self.ports[port] = dict(f)
            self._reply(msg, True, now)
            return
        mode = ubx.split_bits("CFG-PRT", "mode", f["mode"])
        eight_n_one = mode["charLen"] == 0b11 and mode["parity"] & 0b110 == 0b100
        if not eight_n_one or mode["nStopBits"] != 0 or f["baudRate"] not in SUPPORTED_BAUDS:
            self._reply(msg, False, now)
            return
        change = f["baudRate"] != self.uart.baudrate
        if change and not self.ack_baud_change:
            self.stats["acks_lost_to_baud_change"] += 1
            self.uart.set_baudrate(f["baudRate"])
            self._tx_free_us = float(now)
        else:
            self._reply(msg, True, now)
            if change:
                self._pending_baud = f["baudRate"]
        self.in_proto = f["inProtoMask"]
        self.out_proto = f["outProtoMask"]

    def _port_fields(self, port: int) -> dict:
        if port == ubx.PORT_UART1:
            return dict(
                portID=port,
                mode=ubx.MODE_8N1,
                baudRate=self.uart.baudrate,
                inProtoMask=self.in_proto,
                outProtoMask=self.out_proto,
            )
        stored = self.ports.get(port)
        if stored is not None:
            return stored
        return dict(portID=port, inProtoMask=FACTORY_IN, outProtoMask=FACTORY_OUT)

    # -- solutions -------------------------------------------------------------------------

    def _align(self, now: int) -> None:
        period = self.meas_rate_ms * 1000
        self._next_meas_us = (now // period + 1) * period

    def _measure(self, t_e: int) -> None:
        self._next_meas_us = t_e + self.meas_rate_ms * 1000
        self._measurements += 1
        if self._measurements % self.nav_rate:
            return
        self._solutions += 1
        sol = self._solve(t_e)
        due = t_e + self.delay_us
        k = self._solutions
        queue = self._queue
        pvt_rate = self.rates.get(_NAV_PVT_KEY, [0] * 6)[_UART1_SLOT]
        if pvt_rate and k % pvt_rate == 0:
            frame = self._nav_pvt(sol)
            self._last_pvt = frame
            queue.append((due, True, frame))
        if self.out_proto & ubx.PROTO_NMEA:
            if self._txbuf_error:
                self._txbuf_error = False
                queue.append((due, False, nmea.build("GN", "TXT", 1, 1, 0, "txbuf alloc")))
            for name in _NMEA_ORDER:
                rate = self.rates[_NMEA_KEYS[name]][_UART1_SLOT]
                if rate and k % rate == 0:
                    for sentence in self._nmea(name, sol):
                        queue.append((due, False, sentence))

    def _solve(self, t_e: int) -> dict:
        """The solution of epoch ``t_e``: noisy truth, or no fix."""
        s = self.truth.sample(t_e)
        gauss = self._rng.gauss
        sp, sv = self.noise_m / 2, self.vel_noise_mps / 2
        noise = [gauss(0.0, sp) for _ in range(3)] + [gauss(0.0, sv) for _ in range(3)]
        since_on = t_e - self.power_on_us
        has_fix = since_on >= self.ttff_us
        num_sv = self.num_sv
        for start, end, sats in self._dropouts:
            if start <= t_e < end:
                has_fix, num_sv = False, sats
        if since_on < self.ttff_us:
            num_sv = min(num_sv, 3 * since_on // max(self.ttff_us, 1))
        if has_fix:
            n, e, d = (s.pos[i] + noise[i] for i in range(3))
            self._last_position = s.world.geodetic(n, e, d)
            vel = tuple(s.vel[i] + noise[3 + i] for i in range(3))
        else:
            vel = (0.0, 0.0, 0.0)
        utc = self.utc_start + dt.timedelta(microseconds=t_e)
        itow = (self._gps_start_ms + t_e // 1000) % _WEEK_MS
        return dict(
            fix=has_fix,
            position=self._last_position,
            vel=vel,
            num_sv=num_sv,
            utc=utc,
            itow=itow,
        )

    def _nav_pvt(self, sol: dict) -> bytes:
        utc: dt.datetime = sol["utc"]
        fix, position = sol["fix"], sol["position"]
        vn, ve, vd = sol["vel"]
        fields = dict(
            iTOW=sol["itow"],
            year=utc.year,
            month=utc.month,
            day=utc.day,
            hour=utc.hour,
            min=utc.minute,
            sec=utc.second,
            valid=0x07,  # validDate, validTime, fullyResolved
            tAcc=20 if fix else 0xFFFFFFFF,
            nano=utc.microsecond * 1000,
            fixType=3 if fix else 0,
            flags=0x01 if fix else 0x00,
            flags2=0xE0 if fix else 0x00,
            numSV=sol["num_sv"],
            hAcc=round(self.noise_m * 1000) if fix else 0xFFFFFFFF,
            vAcc=round(self.noise_m * 1000) if fix else 0xFFFFFFFF,
            sAcc=round(self.vel_noise_mps * 1000) if fix else 20_000,
            headAcc=(18_000_000 if math.hypot(vn, ve) < 0.5 else 500_000) if fix else 0,
            pDOP=130 if fix else 9999,
        )
        if position is not None:
            lat, lon, alt = position
            fields.update(
                lat=round(lat * 1e7),
                lon=round(lon * 1e7),
                hMSL=round(alt * 1000),
                height=round((alt + self.geoid_sep_m) * 1000),
            )
        if fix:
            fields.update(
                velN=round(vn * 1000),
                velE=round(ve * 1000),
                velD=round(vd * 1000),
                gSpeed=round(math.hypot(vn, ve) * 1000),
                headMot=round(math.degrees(math.atan2(ve, vn)) % 360.0 * 1e5) % 36_000_000,
            )
        return ubx.encode("NAV-PVT", **fields)

    def _nmea(self, name: str, sol: dict) -> list[bytes]:
        utc: dt.datetime = sol["utc"]
        time = nmea.format_time(utc.time())
        fix = sol["fix"]
        position = sol["position"] if fix else None
        if position is not None:
            lat, ns = nmea.format_lat(position[0])
            lon, ew = nmea.format_lon(position[1])
        else:
            lat = ns = lon = ew = None
        speed = math.hypot(sol["vel"][0], sol["vel"][1])
        course = math.degrees(math.atan2(sol["vel"][1], sol["vel"][0])) % 360.0
        knots = speed / _MPS_PER_KNOT if fix else None
        cog = course if fix and speed >= 0.1 else None  # the M8 leaves it empty when still
        pos_mode = "A" if fix else "N"
        status = "A" if fix else "V"
        used = _USED_ORDER[: sol["num_sv"]] if fix else ()
        if name == "GGA":
            return [
                nmea.build(
                    "GN",
                    "GGA",
                    time=time,
                    lat=lat,
                    NS=ns,
                    lon=lon,
                    EW=ew,
                    quality=1 if fix else 0,
                    numSV=min(len(used), 12),
                    HDOP=0.9 if fix else 99.99,
                    alt=position[2] if fix else None,
                    altUnit="M" if fix else None,
                    sep=self.geoid_sep_m if fix else None,
                    sepUnit="M" if fix else None,
                    diffAge=None,
                    diffStation=None,
                )
            ]
        if name == "RMC":
            return [
                nmea.build(
                    "GN",
                    "RMC",
                    time=time,
                    status=status,
                    lat=lat,
                    NS=ns,
                    lon=lon,
                    EW=ew,
                    spd=knots,
                    cog=cog,
                    date=nmea.format_date(utc.date()),
                    mv=None,
                    mvEW=None,
                    posMode=pos_mode,
                )
            ]
        if name == "VTG":
            return [
                nmea.build(
                    "GN",
                    "VTG",
                    cogt=cog,
                    cogtUnit="T",
                    cogm=None,
                    cogmUnit="M",
                    sogn=knots,
                    sognUnit="N",
                    sogk=speed * 3.6 if fix else None,
                    sogkUnit="K",
                    posMode=pos_mode,
                )
            ]
        if name == "GLL":
            return [
                nmea.build(
                    "GN",
                    "GLL",
                    lat=lat,
                    NS=ns,
                    lon=lon,
                    EW=ew,
                    time=time,
                    status=status,
                    posMode=pos_mode,
                )
            ]
        if name == "GSA":
            out = []
            for sky in (_GPS_SKY, _GLO_SKY):
                svids = [s[0] for s in sky if s[0] in used][:12]
                sats = {f"svid_{i:02d}": sv for i, sv in enumerate(svids, 1)}
                out.append(
                    nmea.build(
                        "GN",
                        "GSA",
                        opMode="A",
                        navMode=3 if fix else 1,
                        PDOP=1.3 if fix else 99.99,
                        HDOP=0.9 if fix else 99.99,
                        VDOP=0.94 if fix else 99.99,
                        **sats,
                    )
                )
            return out
        # GSV: the visible sky of each system, four satellites a sentence
        out = []
        for talker, sky in (("GP", _GPS_SKY), ("GL", _GLO_SKY)):
            count = -(-len(sky) // 4)
            for k in range(count):
                group = {}
                for j, (svid, elv, az, cno) in enumerate(sky[4 * k : 4 * k + 4], 1):
                    group[f"svid_{j:02d}"] = svid
                    group[f"elv_{j:02d}"] = elv
                    group[f"az_{j:02d}"] = az
                    group[f"cno_{j:02d}"] = cno if svid in used else None
                out.append(
                    nmea.build(talker, "GSV", numMsg=count, msgNum=k + 1, numSV=len(sky), **group)
                )
        return out
