"""Passive decoding of a cqlog's sensor traffic, chip by chip: ``corequad-sim replay``.

The format is ``docs/cqlog.md`` (``sim_bridge.logs.cqlog``); rerunning our firmware on a log
is ``sim_bridge.logs.rerun``.

Passive decode (``--decode``, the default)
------------------------------------------
Reads the bus traffic chip by chip, whatever firmware produced it, and yields one record (a
JSON-ready dict with ``t``, the time of the event that completed it, and ``sensor``) per
measurement. The chip is told by its address: 0x76/0x77 an MS5611, 0x0C–0x0F an IST8310 (on
any I2C bus); UART port ``gps`` a u-blox receiver. The arithmetic is the driver's own pure
functions (``firmware_ref.drivers``), so a log of our firmware decodes to exactly the values
its drivers computed; the protocol state is rebuilt from the bytes alone:

MS5611 (:class:`Ms5611Decoder`)
    PROM words from the reads after 0xA0–0xAE, checked with the AN520 CRC-4; the pending
    conversion (D1 0x40–0x48, D2 0x50–0x58; a reset 0x1E clears it); the next 3-byte read
    after 0x00 is its result (0: not ready, 0xFFFFFF: stuck high, both counted and not used).
    Each D1 with the latest D2 gives ``pressure_pa`` and ``temperature_c`` (the datasheet
    compensation). The ground reference never crosses the bus: it is rebuilt as the driver
    takes it, the integer mean (Pa × 256) of the first ``baro.ground_samples`` plausible
    pressures (the log header's parameters, else the default); those records have
    ``status`` "ground" and no altitude, later ones ``altitude_m`` above that reference
    (the driver's table, so ``z = −altitude``). A value outside the datasheet's range is
    ``status`` "implausible" (the driver drops it).
IST8310 (:class:`Ist8310Decoder`)
    A register image and the register pointer: a write ``[reg, data...]`` stores the data
    (auto-increment), a read continues from the pointer. Once all six data registers
    0x03–0x08 have been read since the last trigger (CNTL1 write) or sample, the image gives
    a sample: ``raw`` counts, ``field_ut`` (chip frame, µT, 14- or 16-bit as the CNTL3 image
    says) and ``body_ut`` (the axis mapping ``mag.axis_x/y/z`` of the header's parameters;
    no calibration: that is the firmware's business). Data read in the same transaction as
    a STAT1 with DRDY clear is stale: counted ``not_ready``, no sample. ``status``:
    "saturated" (at the chip's range, the driver's :func:`is_saturated`), "overrun" (STAT1
    DOR), else "ok".
NEO-M8 (:class:`GnssDecoder`)
    The received bytes through a ``protocol.gnss.GnssParser`` (reset at each baud change, as
    the driver resets its own); each NAV-PVT, and each GGA (with the RMC of the same time,
    as the driver pairs them), mapped by the driver's ``fix_from_nav_pvt`` /
    ``fix_from_nmea``; ``ned_m`` / ``vel_ned_m_s`` from the first usable fix as home, as the
    driver takes it. The transmitted bytes go through a second parser: the configuration the
    firmware sent is counted in the summary. ``--gps-raw FILE`` runs the same decoder over a
    raw capture (no times: ``t`` is null).

The driver's choice of which fix to use (NAV-PVT over a GGA while NAV-PVT is fresh) is
firmware policy, not decoded: every fix is listed. Two things a passive decoder cannot see:
the driver also resets its GNSS parser when it re-enters a baud rate it already has (a
reprobe after silence), and calibration applied in the firmware.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping
from typing import IO, Any

from firmware_ref.drivers import ist8310 as ist
from firmware_ref.drivers import ms5611 as ms
from firmware_ref.drivers.neo_m8 import (
    GnssFix,
    Home,
    fix_from_nav_pvt,
    fix_from_nmea,
    make_home,
    ned_from_fix,
    velocity_ned,
)
from firmware_ref.params import PARAMS
from protocol.gnss import GnssParser
from protocol.nmea import NmeaFramer
from protocol.stream import DROP_REASONS
from sim_bridge.logs.cqlog import BaudEvent, Event, I2cEvent, LogReader, UartEvent, route

__all__ = [
    "GPS_PORT",
    "GnssDecoder",
    "Ist8310Decoder",
    "LogDecoder",
    "Ms5611Decoder",
    "decode_gps_raw",
    "decode_gps_raw_to",
    "decode_log_to",
    "decoder_for",
    "format_record",
    "gps_raw_summary",
]

GPS_PORT = "gps"
MS5611_ADDRESSES = (ms.ADDRESS_CSB_LOW, ms.ADDRESS_CSB_HIGH)
Q16 = 65536.0

Record = dict[str, Any]


def _param(params: Mapping[str, Any] | None, name: str) -> Any:
    if params is not None and name in params:
        return params[name]
    return PARAMS[name].default


# ---------------------------------------------------------------------------------------------
# MS5611


class Ms5611Decoder:
    """Passive decoder of one MS5611's transactions (see the module docstring).

    Call it with each event of the chip; it returns the measurements the event completes.
    ``stats`` counts transactions, bus errors by code, PROM reads and CRC failures,
    conversions, and every ADC result that gave no measurement and why.
    """

    sensor = "ms5611"

    def __init__(self, ground_samples: int | None = None) -> None:
        self.ground_samples = (
            ground_samples if ground_samples is not None else PARAMS["baro.ground_samples"].default
        )
        self.stats: Counter[str] = Counter()
        self.prom_words: list[int | None] = [None] * 8
        self.prom: tuple[int, ...] | None = None  # the last complete PROM that checked out
        self.pending: str | None = None  # "d1" / "d2": the conversion running
        self.d2: int | None = None
        self.ground_pa_q8: int | None = None
        self._ground_sum = 0
        self._ground_count = 0
        self._latched: int | None = None  # the command whose data the next read returns

    def __call__(self, event: Event) -> list[Record]:
        if not isinstance(event, I2cEvent):
            return []
        st = self.stats
        st["transactions"] += 1
        wr = event.wr
        if event.err is not None:
            st[event.err] += 1
            adc_read = wr[0] == ms.CMD_ADC_READ if wr else self._latched == ms.CMD_ADC_READ
            if adc_read:
                self.pending = None  # the result is lost (the driver converts again)
            self._latched = None
            return []
        if len(wr) > 1:
            st["bad_command"] += 1
            return []
        if wr:
            self._command(wr[0])
        if not event.rd:
            return []
        cmd, self._latched = self._latched, None
        if cmd is None:
            st["read_without_command"] += 1
            return []
        if cmd == ms.CMD_ADC_READ:
            return self._adc(event.t, event.rd)
        self._prom_word((cmd - ms.CMD_PROM_RD) >> 1, event.rd)
        return []

    def _command(self, cmd: int) -> None:
        st = self.stats
        self._latched = None
        if cmd == ms.CMD_RESET:
            st["resets"] += 1
            self.pending = None
        elif ms.CMD_PROM_RD <= cmd <= ms.CMD_PROM_RD + 14 and not cmd & 1:
            self._latched = cmd
        elif cmd & 0xE0 == ms.CMD_ADC_CONV and (cmd & 0x0F) in ms.OSR_CODES.values():
            d2 = cmd & ms.CMD_ADC_D2
            st["conversions_d2" if d2 else "conversions_d1"] += 1
            self.pending = "d2" if d2 else "d1"
        elif cmd == ms.CMD_ADC_READ:
            self._latched = cmd
        else:
            st["bad_command"] += 1

    def _prom_word(self, n: int, rd: bytes) -> None:
        if len(rd) != 2:
            self.stats["short_read"] += 1
            return
        self.prom_words[n] = (rd[0] << 8) | rd[1]
        if n != 7:
            return
        self.stats["prom_reads"] += 1
        words = self.prom_words
        if any(w is None for w in words):
            self.stats["prom_incomplete"] += 1
            return
        if ms.prom_valid(words):  # type: ignore[arg-type]
            self.prom = tuple(words)  # type: ignore[arg-type]
        else:
            self.stats["prom_crc"] += 1
            self.prom = None

    def _adc(self, t: int, rd: bytes) -> list[Record]:
        st = self.stats
        if len(rd) != 3:
            st["short_read"] += 1
            return []
        raw = (rd[0] << 16) | (rd[1] << 8) | rd[2]
        kind = self.pending
        if kind is None:
            st["adc_without_conversion"] += 1
            return []
        if raw == ms.ADC_NOT_READY:
            st["adc_not_ready"] += 1  # the conversion may still finish: keep it pending
            return []
        self.pending = None
        if raw == ms.ADC_STUCK_HIGH:
            st["adc_stuck_high"] += 1
            return []
        if kind == "d2":
            self.d2 = raw
            st["temperatures"] += 1
            return []
        if self.prom is None:
            st["no_prom"] += 1
            return []
        if self.d2 is None:
            st["no_temperature"] += 1
            return []
        p, temp = ms.compensate(self.prom, raw, self.d2)
        record: Record = {
            "t": t,
            "sensor": self.sensor,
            "pressure_pa": p,
            "temperature_c": temp / 100,
            "temperature_centi_c": temp,
            "altitude_m": None,
            "d1": raw,
            "d2": self.d2,
            "status": "ok",
        }
        st["measurements"] += 1
        if not (
            ms.PRESSURE_MIN_PA <= p <= ms.PRESSURE_MAX_PA and ms.TEMP_MIN <= temp <= ms.TEMP_MAX
        ):
            st["implausible"] += 1
            record["status"] = "implausible"
            return [record]
        if self.ground_pa_q8 is None:
            self._ground_sum += p
            self._ground_count += 1
            if self._ground_count < self.ground_samples:
                record["status"] = "ground"
                st["ground"] += 1
                return [record]
            self.ground_pa_q8 = (self._ground_sum << 8) // self._ground_count
        record["altitude_m"] = ms.pressure_to_altitude(p, self.ground_pa_q8) / Q16
        return [record]

    def summary(self) -> str:
        ground = "not taken" if self.ground_pa_q8 is None else f"{self.ground_pa_q8 / 256:.2f} Pa"
        prom = "ok" if self.prom is not None else "not read or invalid"
        return f"PROM {prom}, ground reference {ground}"


# ---------------------------------------------------------------------------------------------
# IST8310

_DATA_REGS = frozenset(range(ist.DATAXL, ist.DATAZH + 1))


class Ist8310Decoder:
    """Passive decoder of one IST8310's transactions (see the module docstring): a register
    image fed by every write and read. ``axes`` maps the chip frame to the body frame
    (``mag.axis_x/y/z``); ``res16`` is the scale to assume until a CNTL3 value is seen."""

    sensor = "ist8310"

    def __init__(self, axes: tuple[int, int, int] = (1, 2, -3), res16: bool = False) -> None:
        if sorted(abs(a) for a in axes) != [1, 2, 3]:
            raise ValueError(f"axis mapping {axes!r} is not a signed permutation of 1, 2, 3")
        self.axes = tuple(axes)
        self.default_res16 = res16
        self.stats: Counter[str] = Counter()
        self.regs: list[int | None] = [None] * 256
        self.pointer: int | None = None
        self._data_seen: set[int] = set()
        self._stat1: int | None = None  # the last STAT1 read since the last sample

    @property
    def res16(self) -> bool:
        cntl3 = self.regs[ist.CNTL3]
        return self.default_res16 if cntl3 is None else bool(cntl3 & ist.CNTL3_16BIT)

    def __call__(self, event: Event) -> list[Record]:
        if not isinstance(event, I2cEvent):
            return []
        st = self.stats
        st["transactions"] += 1
        if event.err is not None:
            st[event.err] += 1
            self.pointer = None  # where a failed transaction left it is unknown
            return []
        wr = event.wr
        if wr:
            self.pointer = wr[0]
            for value in wr[1:]:
                self._written(self.pointer, value)
                self.pointer = (self.pointer + 1) & 0xFF
        if not event.rd:
            return []
        if self.pointer is None:
            st["read_without_address"] += 1
            return []
        regs = self.regs
        ptr = self.pointer
        stale = False
        data: set[int] = set()
        for value in event.rd:
            regs[ptr] = value
            if ptr == ist.STAT1:
                self._stat1 = value
                stale = not value & ist.STAT1_DRDY
            elif ptr in _DATA_REGS:
                data.add(ptr)
            elif ptr == ist.WAI and value != ist.DEVICE_ID:
                st["bad_id"] += 1
            ptr = (ptr + 1) & 0xFF
        self.pointer = ptr
        if not data:
            return []
        if stale:
            st["not_ready"] += 1
            return []
        self._data_seen |= data
        if len(self._data_seen) < len(_DATA_REGS):
            return []
        return [self._sample(event.t)]

    def _written(self, reg: int, value: int) -> None:
        self.regs[reg] = value
        if reg == ist.CNTL1 and value & 0x0F == ist.CNTL1_SINGLE:
            self.stats["triggers"] += 1
            self._data_seen.clear()
            self._stat1 = None
        elif reg == ist.CNTL2 and value & ist.CNTL2_SRST:
            self.stats["resets"] += 1
            self.regs = [None] * 256  # power-on values, not known from the bus
            self._data_seen.clear()
            self._stat1 = None

    def _sample(self, t: int) -> Record:
        regs = self.regs
        raw = ist.unpack_xyz(bytes(regs[ist.DATAXL : ist.DATAZH + 1]))  # type: ignore[arg-type]
        res16 = self.res16
        field = ist.counts_to_ut(raw, res16=res16)
        status = "ok"
        if ist.is_saturated(raw, res16=res16):
            status = "saturated"
        elif self._stat1 is not None and self._stat1 & ist.STAT1_DOR:
            status = "overrun"
        self.stats["measurements"] += 1
        if status != "ok":
            self.stats[status] += 1
        self._data_seen.clear()
        self._stat1 = None
        return {
            "t": t,
            "sensor": self.sensor,
            "field_ut": list(field),
            "body_ut": list(ist.body_from_chip(field, self.axes)),
            "raw": list(raw),
            "res16": res16,
            "status": status,
        }

    def summary(self) -> str:
        return f"{'16' if self.res16 else '14'}-bit output, axes {self.axes}"


# ---------------------------------------------------------------------------------------------
# NEO-M8


def _q16_list(values: Iterable[int]) -> list[float]:
    return [v / Q16 for v in values]


class GnssDecoder:
    """Passive decoder of a u-blox receiver's UART (see the module docstring): fixes from
    NAV-PVT and GGA(+RMC); ``stats`` counts bytes, frames by name (``rx:NAV-PVT``,
    ``rx:GNGSV``, ``tx:CFG-PRT``, ...), baud changes and the parser's drops."""

    sensor = "neo_m8"

    def __init__(self) -> None:
        self.stats: Counter[str] = Counter()
        self.rx = GnssParser(nmea=NmeaFramer(numbers=False))  # as the driver frames it
        self.tx = GnssParser(nmea=NmeaFramer(numbers=False))
        self.home: Home | None = None
        self.baud: int | None = None
        self._rmc: Any = None

    def __call__(self, event: Event) -> list[Record]:
        if isinstance(event, UartEvent):
            if event.dir == "rx":
                return self.feed(event.data, event.t)
            self.stats["tx_bytes"] += len(event.data)
            for msg in self.tx.feed(event.data):
                self.stats["tx:" + _msg_name(msg)] += 1
            return []
        if isinstance(event, BaudEvent):
            if not event.initial:
                self.stats["baud_changes"] += 1
                self.rx.reset()  # a frame begun at the old rate is garbage (as the driver)
                self._rmc = None
            self.baud = event.baud
        return []

    def feed(self, data: bytes, t: int | None) -> list[Record]:
        """The fixes completed by received ``data`` (at time ``t``; None for a raw file)."""
        self.stats["rx_bytes"] += len(data)
        return self._messages(self.rx.feed(data), t)

    def flush(self, t: int | None = None) -> list[Record]:
        """The end of the stream: what the parser still holds."""
        return self._messages(self.rx.flush(), t)

    def _messages(self, messages: list[Any], t: int | None) -> list[Record]:
        out = []
        for msg in messages:
            name = msg.name
            self.stats["rx:" + _msg_name(msg)] += 1
            if msg.protocol == "ubx":
                if name == "NAV-PVT" and msg.fields:
                    out.append(self._fix("NAV-PVT", fix_from_nav_pvt(msg), t))
            elif name == "RMC":
                self._rmc = msg
            elif name == "GGA":
                rmc = self._rmc
                if rmc is not None and rmc.fields.get("time") != msg.fields.get("time"):
                    rmc = None
                try:
                    fix = fix_from_nmea(msg, rmc)
                except ValueError:
                    self.stats["nmea_malformed"] += 1
                    continue
                record = self._fix("GGA", fix, t)
                record["talker"] = msg.talker
                record["with_rmc"] = rmc is not None
                out.append(record)
        return out

    def _fix(self, name: str, fix: GnssFix, t: int | None) -> Record:
        self.stats["fixes"] += 1
        record: Record = {"t": t, "sensor": self.sensor, "msg": name, **fix.as_dict()}
        usable = fix.usable
        record["usable"] = usable
        if usable:
            if self.home is None:
                self.home = make_home(fix.lat_e7, fix.lon_e7, fix.height_msl_mm, fix.height_mm)
            record["ned_m"] = _q16_list(ned_from_fix(fix, self.home))
            record["vel_ned_m_s"] = _q16_list(velocity_ned(fix))
        else:
            self.stats["unusable"] += 1
            record["ned_m"] = record["vel_ned_m_s"] = None
        return record

    def drops(self) -> dict[str, int]:
        dropped = self.rx.stats.dropped
        return {reason: dropped[reason] for reason in DROP_REASONS if dropped[reason]}

    def summary(self) -> str:
        home = (
            "none"
            if self.home is None
            else f"lat {self.home.lat_e7 * 1e-7:.7f} lon {self.home.lon_e7 * 1e-7:.7f}"
        )
        dropped = self.rx.stats.total_dropped_bytes
        detail = ", ".join(f"{k} {v}" for k, v in self.drops().items())
        return f"home {home}; dropped {dropped} bytes" + (f" ({detail})" if detail else "")


def _msg_name(msg: Any) -> str:
    return msg.talker + msg.name if msg.protocol == "nmea" else msg.name


Decoder = Ms5611Decoder | Ist8310Decoder | GnssDecoder


def decoder_for(key: tuple, params: Mapping[str, Any] | None = None) -> Decoder | None:
    """The passive decoder for a device key of ``sim_bridge.logs.cqlog.device_key``, or None
    if no chip this project knows sits there. ``params`` (the log header's) sets the ground
    sample count and the compass axis mapping."""
    if key[0] == "i2c":
        addr = key[2]
        if addr in MS5611_ADDRESSES:
            return Ms5611Decoder(_param(params, "baro.ground_samples"))
        if addr in ist.I2C_ADDRESSES:
            axes = tuple(_param(params, f"mag.axis_{c}") for c in "xyz")
            return Ist8310Decoder(axes, bool(_param(params, "mag.res16")))  # type: ignore[arg-type]
        return None
    if key[0] == "uart" and key[1] == GPS_PORT:
        return GnssDecoder()
    return None


class _Decoders(Mapping):
    """The decoders of a log, made on first sight of each chip (for ``route``)."""

    def __init__(self, params: Mapping[str, Any] | None) -> None:
        self.params = params
        self.made: dict[tuple, Decoder | None] = {}

    def __getitem__(self, key: tuple) -> Decoder:
        if key not in self.made:
            self.made[key] = decoder_for(key, self.params)
        decoder = self.made[key]
        if decoder is None:
            raise KeyError(key)
        return decoder

    def __iter__(self) -> Iterator[tuple]:
        return (k for k, d in self.made.items() if d is not None)

    def __len__(self) -> int:
        return sum(d is not None for d in self.made.values())


def device_name(key: tuple) -> str:
    """``i2c0:0x77`` or ``uart:gps`` (as divergences name devices)."""
    return f"i2c{key[1]}:0x{key[2]:02x}" if key[0] == "i2c" else f"uart:{key[1]}"


class LogDecoder:
    """The passive decode of one cqlog: iterate for the records, in time order; then
    :meth:`summary` lists counts and errors per chip and the log's state.

    Raises ``CqlogError`` (a ``ValueError``) for a bad header at once, or for a corrupt
    line when iteration reaches it; ``OSError`` if the file cannot be read.
    """

    def __init__(self, source: str | os.PathLike | IO[bytes]) -> None:
        self.reader = LogReader(source)
        self.header = self.reader.header
        params = self.header.get("params")
        self.params = params if isinstance(params, Mapping) else None
        self.decoders = _Decoders(self.params)
        self.unrouted: Counter = Counter()
        self.counts: Counter[str] = Counter()
        self.last_t: int | None = None

    def __iter__(self) -> Iterator[Record]:
        for record in route(self._timed(), self.decoders, self.unrouted):
            key = record["sensor"] + (":" + record["msg"] if "msg" in record else "")
            self.counts[key] += 1
            yield record

    def _timed(self) -> Iterator[Event]:
        for event in self.reader:
            self.last_t = event.t
            yield event

    def summary(self) -> list[str]:
        reader = self.reader
        if reader.truncated:
            state = "cut off mid-line (decoded up to its last complete event)"
        elif reader.complete:
            state = "complete"
        else:
            state = "without an end marker (cut short)"
        end = "" if self.last_t is None else f", last t={self.last_t} µs"
        lines = [
            f"{sum(self.counts.values())} measurements from {reader.events_read} events; "
            f"log {state}{end}"
        ]
        lines += [f"  {name}: {n}" for name, n in sorted(self.counts.items())]
        for key, decoder in sorted(self.decoders.made.items(), key=lambda kv: str(kv[0])):
            if decoder is None:
                continue
            stats = " ".join(f"{k}={v}" for k, v in sorted(decoder.stats.items()))
            lines.append(f"{decoder.sensor} ({device_name(key)}): {decoder.summary()}")
            lines.append(f"  {stats}")
        if self.unrouted:
            other = ", ".join(f"{device_name(k)} {n}" for k, n in sorted(self.unrouted.items()))
            lines.append(f"not decoded (no known chip): {other}")
        if reader.skipped:
            lines.append(f"events of unknown kinds skipped: {reader.skipped}")
        return lines


def decode_gps_raw(
    stream: IO[bytes], block_size: int = 1 << 16
) -> tuple[Iterator[Record], GnssDecoder]:
    """The fixes of a raw receiver capture (a u-center ``.ubx`` file, an NMEA text log), as
    (records, decoder); ``decoder.stats`` is final once the records are exhausted."""
    decoder = GnssDecoder()

    def records() -> Iterator[Record]:
        while block := stream.read(block_size):
            yield from decoder.feed(block, None)
        yield from decoder.flush()

    return records(), decoder


def gps_raw_summary(decoder: GnssDecoder) -> list[str]:
    stats = decoder.stats
    frames = {k[3:]: v for k, v in stats.items() if k.startswith("rx:")}
    lines = [f"{stats['fixes']} fixes from {stats['rx_bytes']} bytes"]
    lines += [f"  {name}: {n}" for name, n in sorted(frames.items())]
    lines.append(f"neo_m8: {decoder.summary()}")
    return lines


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6f}".rstrip("0").rstrip(".") if value == value else "nan"
    if isinstance(value, (list, tuple)):
        return "(" + ", ".join(_fmt(v) for v in value) + ")"
    return str(value)


_TEXT_SKIP = frozenset(("t", "sensor", "msg"))


def format_record(record: Record, as_json: bool = False) -> str:
    """One output line: the JSON object, or ``t=... sensor [msg] key=value ...``."""
    if as_json:
        return json.dumps(record, separators=(",", ":"))
    t = record["t"]
    head = f"t={'-' if t is None else t} {record['sensor']}"
    if "msg" in record:
        head += " " + record["msg"]
    body = " ".join(
        f"{k}={_fmt(v)}" for k, v in record.items() if k not in _TEXT_SKIP and v is not None
    )
    return f"{head} {body}"


def decode_log_to(stream: IO[bytes], out: IO[str], as_json: bool) -> list[str]:
    """Decode a cqlog to ``out``, one line (or JSON object) per measurement; returns the
    summary for stderr. A bad header or a corrupt line raises ``CqlogError``."""
    decoder = LogDecoder(stream)
    for record in decoder:
        out.write(format_record(record, as_json) + "\n")
    out.flush()
    return decoder.summary()


def decode_gps_raw_to(stream: IO[bytes], out: IO[str], as_json: bool) -> list[str]:
    """Decode a raw receiver capture (UBX and NMEA bytes) to ``out``; returns the summary."""
    records, decoder = decode_gps_raw(stream)
    for record in records:
        out.write(format_record(record, as_json) + "\n")
    out.flush()
    return gps_raw_summary(decoder)
