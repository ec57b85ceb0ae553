"""MS5611-01BA03 barometer driver: a non-blocking state machine on the I2C HAL.

Facts are from ``shared/reference/sensors.md`` §1 (datasheet, AN520, PX4, ArduPilot and
Betaflight drivers); section numbers below refer to it.

The chip's protocol as this driver runs it
------------------------------------------
The MS5611 has no registers, only one-byte commands (§1.2), at 7-bit address 0x77 (CSB low)
or 0x76 (CSB high) (§1.1). Words are MSB first.

::

    RESET   write 0x1E; wait RESET_TIME_US = 2.8 ms (PROM reload)
    PROM    for n = 0..7: write 0xA0 + 2n, read 2 bytes (one word per tick)
            AN520 CRC-4 over the 8 words (the CRC sits in word 7 bits 3..0) and a blank check
            (all 0x0000 / all 0xFFFF): bad → RESET and re-read, at most baro.prom_tries
            times, then FAILED for good (the driver never reports a pressure from a bad PROM)
    START   write 0x50|osr (D2, temperature) or 0x40|osr (D1, pressure); one D2, then
            baro.pressure_per_temp D1, then D2 again ... (PX4: 1:3, ArduPilot: 1:4)
    READ    once the *maximum* conversion time of the OSR has passed (§1.3 max column:
            600, 1170, 2280, 4540, 9040 µs): write 0x00, read 3 bytes (24-bit D1/D2)
            0        → the conversion had not finished (or never started): counted as
                       ``adc_not_ready``, not used, conversion restarted
            0xFFFFFF → the bus read all ones (SDA/MISO stuck high, as ArduPilot treats
                       it): counted as ``adc_stuck_high``, not used
    next START at (start of this conversion + baro.interval_us), or at once if later

The first baro.ground_samples pressures are averaged into the ground reference
(``ground_pa_q8``, Pa × 256); from then on every D1 gives a published measurement: ``z``
(NED z relative to the ground reference, Q16 m, negative above it), ``pressure_pa`` (Pa),
``temperature_centi_c`` (0.01 °C), ``t_us`` (the tick it was read) and ``seq`` (+1 each).

Defaults: OSR 1024 as PX4 and ArduPilot ("to reduce the self-heating effect"), a 10 ms
conversion interval and 1 temperature per 3 pressures as PX4: 75 pressures/s. (OSR 4096,
Betaflight's choice, has half the RMS noise, 0.012 vs 0.027 mbar, but 9 ms conversions at
this interval keep the ADC running 90 % of the time, and the altitude filter's 5 Hz
low-pass gets 4 times fewer samples to average.)

Health
------
- INIT until the PROM is good and the ground reference is taken.
- OK while conversions succeed.
- DEGRADED (from OK) as soon as a transaction or a conversion fails: a NACK, a stuck bus, a
  short read, an ADC read of 0 or 0xFFFFFF, or a compensated value outside the datasheet's
  range (10..1200 mbar, −40..85 °C). Each failure is counted in ``stats`` and retried after
  a :class:`Backoff` delay (baro.retry_min_us doubling to baro.retry_max_us; after a failed
  conversion command at least one conversion time, so a command the chip did receive is
  never disturbed by the retry, §1.2).
- Every baro.reinit_after failures in a row: re-init (reset + PROM, counted as ``reinit``);
  the ground reference is kept.
- FAILED after baro.fail_after failures in a row; the driver keeps retrying at the
  back-off's pace and the first good pressure brings it back to OK. A bad PROM (above) is
  FAILED for good; only :meth:`Ms5611.restart` (a power cycle) tries again.
- FAILED while the raw pressure (D1) has repeated itself bit for bit for baro.stuck_ms
  (a frozen chip; a real one's last bits move with every conversion), counted as ``stuck``;
  no pressure is published until D1 moves again, which brings it back to OK.
- ``update`` never raises: HAL errors (``HalError``) are caught; the arithmetic has no
  division and cannot raise on any 24-bit input.

Arithmetic (C-portable)
-----------------------
Compensation (§1.6, §1.7) is integer with int64 intermediates (the ranges of §1.6 fit; the
largest product D1·SENS < 2^57), and every division by a power of two of the datasheet is an
arithmetic right shift (floor), as PX4 and Betaflight compute it. For a negative dT, floor
and C's truncating ``/`` differ by one count: with Betaflight's < −15 °C vector shifts give
TEMP −2710 and P 90613 (its unit test), truncation −2709 and 90615. In C, ``>>`` of a negative
signed value is implementation-defined before C23 but arithmetic on GCC/Clang (ESP32's
Xtensa and RISC-V toolchains included), which is what the firmware relies on.

Altitude (§1.10): the ICAO standard atmosphere (the PX4 form with ICAO constants),
relative to the ground reference p0::

    h(p) = h_ISA(p) − h_ISA(p0) = (T_g / L) · (1 − (p / p0)^(R·L/g)),
    T_g = 288.15 K · (p0 / 101325 Pa)^(R·L/g)   (the ISA temperature at the ground)

— ArduPilot's ``get_altitude_difference`` with the standard-atmosphere ground temperature
rather than the measured one (the die is warmer than the air). This is the exact inverse of
the atmosphere the simulation uses. Per sample the firmware does not compute a power: at
start-up (module import, before the first tick; in C a ``const`` table) the standard pressure
altitude h_ISA is tabulated, Q16 m, every 32 Pa of absolute pressure over the sensor's
1000..120000 Pa (3720 int32, 14.5 KB); when the ground reference is taken its h_ISA(p0) is one
integer interpolation, and each sample is another (int64 product) and a subtraction. Its
error against the exact formula (tests/firmware/drivers/test_ms5611.py checks each bound): over
−100..+1000 m relative, below 0.15 mm for grounds from sea level to 1000 m (90..110 kPa) and
below 0.3 mm for any ground down to 50 kPa (5.5 km); over −32768..+8192 Pa of p − p0 below
0.2 mm (90..110 kPa), 2 mm for a 50 kPa ground (where that reaches 7 km up). Outside the
table the end segments are extrapolated linearly. One pressure LSB (1 Pa) is 8.3 cm at sea
level: the input's quantisation, not the conversion, limits the resolution.

Not handled: the MS5607 (§1.9), whose OFF/SENS scaling differs; one read with these
formulas gives about half the true pressure. PX4 detects it by a < 520 mbar heuristic;
this driver assumes an MS5611.

Cost (CPython 3.11, timeit): an idle tick is one comparison, ~0.05 µs; a tick with a
transaction costs the driver 0.3 µs (a conversion command), 0.5 µs (a D2 read) and 2.3 µs
(a D1 read with compensation, altitude and publication) on a bus that answers at once; the
virtual chip's answer adds ~45 µs per conversion (its inverse compensation). Driver and
chip together average ~6 µs per 1 kHz tick, 6 ms per simulated second.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from typing import NamedTuple

from firmware_ref import fixed as fx
from firmware_ref.drivers.base import Backoff, Health
from firmware_ref.hal import HalError, I2cBus, I2cBusStuck, I2cNack
from firmware_ref.params import Params

__all__ = [
    "ADDRESS_CSB_HIGH",
    "ADDRESS_CSB_LOW",
    "CMD_ADC_CONV",
    "CMD_ADC_D1",
    "CMD_ADC_D2",
    "CMD_ADC_READ",
    "CMD_PROM_RD",
    "CMD_RESET",
    "CONVERSION_TIME_MAX_US",
    "ISA_HEIGHT_TABLE",
    "OSR_CODES",
    "RESET_TIME_US",
    "AltitudeTable",
    "Compensation",
    "Ms5611",
    "altitude_exact",
    "compensate",
    "compensation_terms",
    "crc4",
    "isa_height",
    "isa_height_q16",
    "pressure_to_altitude",
    "prom_valid",
]

# -- the chip (sensors.md §1.1-§1.3) -----------------------------------------------------------
ADDRESS_CSB_LOW = 0x77
ADDRESS_CSB_HIGH = 0x76
CMD_RESET = 0x1E
CMD_ADC_READ = 0x00
CMD_ADC_CONV = 0x40
CMD_ADC_D1 = 0x00
CMD_ADC_D2 = 0x10
CMD_PROM_RD = 0xA0  # + 2·n, n = 0..7
OSR_CODES = {256: 0x00, 512: 0x02, 1024: 0x04, 2048: 0x06, 4096: 0x08}
CONVERSION_TIME_MAX_US = {256: 600, 512: 1170, 1024: 2280, 2048: 4540, 4096: 9040}
RESET_TIME_US = 2800
ADC_NOT_READY = 0
ADC_STUCK_HIGH = 0xFFFFFF

# the datasheet's operating range: what a compensated value outside it is (a spoiled read)
PRESSURE_MIN_PA = 1000
PRESSURE_MAX_PA = 120_000
TEMP_MIN = -4000
TEMP_MAX = 8500

# -- the ICAO standard atmosphere (set-up only) -------------------------------------------------
ISA_T0_K = 288.15
ISA_P0_PA = 101_325.0
ISA_LAPSE_K_PER_M = 0.0065
ISA_G = 9.80665
ISA_R = 287.05287  # J/(kg·K)
ISA_EXPONENT = ISA_R * ISA_LAPSE_K_PER_M / ISA_G  # 0.190263

ALT_TABLE_SHIFT = 5  # 32 Pa per step
ALT_TABLE_FIRST_PA = PRESSURE_MIN_PA  # the absolute pressure of entry 0
ALT_TABLE_LEN = ((PRESSURE_MAX_PA - PRESSURE_MIN_PA) >> ALT_TABLE_SHIFT) + 2  # to ≥ 120 kPa
_SEG_SHIFT = ALT_TABLE_SHIFT + 8  # one step in Q8 Pa
_SEG_ROUND = 1 << (_SEG_SHIFT - 1)
_FIRST_Q8 = ALT_TABLE_FIRST_PA << 8


# -- pure functions (the firmware's arithmetic; the log decoder reuses them) ---------------------


def crc4(words: Sequence[int]) -> int:
    """The AN520 CRC-4 of the 8 PROM words (word 7's low byte, which holds the CRC, is
    taken as zero). Compare it with ``words[7] & 0xF``."""
    rem = 0
    for i in range(16):
        word = words[i >> 1] if i < 14 else words[7] & 0xFF00
        rem ^= (word >> 8) if i & 1 == 0 else (word & 0xFF)
        for _ in range(8):
            rem = ((rem << 1) ^ 0x3000) if rem & 0x8000 else (rem << 1)
            rem &= 0xFFFF
    return (rem >> 12) & 0xF


def prom_valid(words: Sequence[int]) -> bool:
    """A PROM the driver will use: 8 words, the CRC-4 matches, and not blank (an all-zero
    PROM has a matching CRC of 0; all 0xFFFF is what a bus that reads ones gives)."""
    if len(words) != 8 or all(w == 0 for w in words) or all(w == 0xFFFF for w in words):
        return False
    return crc4(words) == words[7] & 0xF


class Compensation(NamedTuple):
    """The datasheet's intermediate values (§1.6, §1.7). ``temp``, ``off`` and ``sens`` are
    after the second-order terms ``t2``, ``off2``, ``sens2`` are subtracted."""

    dt: int
    temp: int  # 0.01 °C
    off: int
    sens: int
    t2: int
    off2: int
    sens2: int
    p: int  # Pa (0.01 mbar)


def compensation_terms(prom: Sequence[int], d1: int, d2: int) -> Compensation:
    """First- and second-order compensation of raw D1 (pressure) and D2 (temperature) with
    the PROM coefficients C1..C6 (``prom[1..6]``), in int64 arithmetic with every 2^n
    division an arithmetic right shift."""
    c1, c2, c3, c4, c5, c6 = prom[1], prom[2], prom[3], prom[4], prom[5], prom[6]
    dt = d2 - (c5 << 8)
    temp = 2000 + ((dt * c6) >> 23)
    off = (c2 << 16) + ((c4 * dt) >> 7)
    sens = (c1 << 15) + ((c3 * dt) >> 8)
    t2 = off2 = sens2 = 0
    if temp < 2000:
        t2 = (dt * dt) >> 31
        cold = (temp - 2000) * (temp - 2000)
        off2 = (5 * cold) >> 1
        sens2 = (5 * cold) >> 2
        if temp < -1500:
            very_cold = (temp + 1500) * (temp + 1500)
            off2 += 7 * very_cold
            sens2 += (11 * very_cold) >> 1
        temp -= t2
        off -= off2
        sens -= sens2
    p = (((d1 * sens) >> 21) - off) >> 15
    return Compensation(dt, temp, off, sens, t2, off2, sens2, p)


def compensate(prom: Sequence[int], d1: int, d2: int) -> tuple[int, int]:
    """(pressure in Pa, temperature in 0.01 °C) from raw D1, D2 and the PROM words."""
    c = compensation_terms(prom, d1, d2)
    return c.p, c.temp


def altitude_exact(pressure_pa: float, ground_pa: float) -> float:
    """Height (m, up) of ``pressure_pa`` above the level of ``ground_pa`` in the ICAO
    standard atmosphere (float; the reference the fixed-point table is held to)."""
    t_ground = ISA_T0_K * (ground_pa / ISA_P0_PA) ** ISA_EXPONENT
    return t_ground / ISA_LAPSE_K_PER_M * (1.0 - (pressure_pa / ground_pa) ** ISA_EXPONENT)


def isa_height(pressure_pa: float) -> float:
    """The standard pressure altitude h_ISA (m above the 101325 Pa level) of a pressure
    (float; what the start-up table holds)."""
    return ISA_T0_K / ISA_LAPSE_K_PER_M * (1.0 - (pressure_pa / ISA_P0_PA) ** ISA_EXPONENT)


#: h_ISA (Q16 m) every 2^ALT_TABLE_SHIFT Pa from ALT_TABLE_FIRST_PA: built once at import
ISA_HEIGHT_TABLE: tuple[int, ...] = tuple(
    fx.from_float(isa_height(ALT_TABLE_FIRST_PA + (k << ALT_TABLE_SHIFT)))
    for k in range(ALT_TABLE_LEN)
)


def isa_height_q16(pressure_pa_q8: int) -> int:
    """h_ISA (Q16 m) of a pressure in Pa × 256, interpolated in :data:`ISA_HEIGHT_TABLE`
    (the end segments extended beyond it). Integer arithmetic only."""
    u = pressure_pa_q8 - _FIRST_Q8
    i = u >> _SEG_SHIFT
    if i < 0:
        i = 0
    elif i > ALT_TABLE_LEN - 2:
        i = ALT_TABLE_LEN - 2
    t = ISA_HEIGHT_TABLE
    h0 = t[i]
    return h0 + (((t[i + 1] - h0) * (u - (i << _SEG_SHIFT)) + _SEG_ROUND) >> _SEG_SHIFT)


class AltitudeTable:
    """Pressure → height above the ground reference, Q16 m: h_ISA(p) − h_ISA(p0), both
    from the start-up table (see the module docstring). Integer arithmetic only."""

    __slots__ = ("_h0", "ground_pa_q8")

    def __init__(self, ground_pa_q8: int) -> None:
        if not PRESSURE_MIN_PA << 8 <= ground_pa_q8 <= PRESSURE_MAX_PA << 8:
            raise ValueError(f"ground pressure {ground_pa_q8 >> 8} Pa is out of range")
        self.ground_pa_q8 = ground_pa_q8
        self._h0 = isa_height_q16(ground_pa_q8)

    def height_q16(self, pressure_pa: int) -> int:
        """Height (Q16 m, up positive) of an integer pressure in Pa."""
        return fx.sat(isa_height_q16(pressure_pa << 8) - self._h0)


def pressure_to_altitude(pressure_pa: int, ground_pa_q8: int) -> int:
    """Height above the ground reference (Q16 m, up positive) as the driver computes it, from
    an integer pressure (Pa) and the ground reference (Pa × 256)."""
    return AltitudeTable(ground_pa_q8).height_q16(pressure_pa)


# -- the driver ---------------------------------------------------------------------------------

_RESET, _PROM, _START, _READ, _DEAD = range(5)
_NEVER = 1 << 62
_PROM_CMDS = tuple(bytes([CMD_PROM_RD + 2 * n]) for n in range(8))
_RESET_CMD = bytes([CMD_RESET])
_ADC_READ_CMD = bytes([CMD_ADC_READ])


class Ms5611:
    """The MS5611 driver (see the module docstring for the protocol and health rules).

    ``update(now_us)`` once per tick. Outputs: ``z`` (Q16 m, NED, relative to the ground
    reference), ``pressure_pa``, ``temperature_centi_c``, ``t_us``, ``seq``; ``health``,
    ``stats`` (a Counter: nack, bus_stuck, bus_error, short_read, adc_not_ready,
    adc_stuck_high, implausible, stuck, prom_crc, prom_blank, reinit), ``prom`` (the 8 words once
    valid), ``ground_pa_q8``.
    """

    __slots__ = (
        "_addr",
        "_alt",
        "_backoff",
        "_bus",
        "_cmd_d1",
        "_cmd_d2",
        "_conv_start",
        "_conv_us",
        "_d1_last",
        "_d1_since",
        "_d2",
        "_due_us",
        "_errors",
        "_fail_after",
        "_ground_count",
        "_ground_n",
        "_ground_sum",
        "_interval",
        "_left",
        "_prom_failures",
        "_prom_index",
        "_prom_tries",
        "_prom_words",
        "_ratio",
        "_reading_d2",
        "_reinit_after",
        "_state",
        "_stuck_us",
        "ground_pa_q8",
        "health",
        "pressure_pa",
        "prom",
        "seq",
        "stats",
        "t_us",
        "temperature_centi_c",
        "z",
    )

    def __init__(self, bus: I2cBus, params: Params, address: int = ADDRESS_CSB_LOW) -> None:
        if address not in (ADDRESS_CSB_LOW, ADDRESS_CSB_HIGH):
            raise ValueError(f"MS5611 address 0x{address:02X}: must be 0x77 (CSB low) or 0x76")
        osr = params["baro.osr"]
        if osr not in OSR_CODES:
            raise ValueError(
                f"parameter baro.osr: {osr!r} is not one of 256, 512, 1024, 2048, 4096"
            )
        self._bus = bus
        self._addr = address
        self._conv_us = CONVERSION_TIME_MAX_US[osr]
        self._cmd_d1 = bytes([CMD_ADC_CONV | CMD_ADC_D1 | OSR_CODES[osr]])
        self._cmd_d2 = bytes([CMD_ADC_CONV | CMD_ADC_D2 | OSR_CODES[osr]])
        self._ratio = params["baro.pressure_per_temp"]
        self._interval = params["baro.interval_us"]
        self._ground_n = params["baro.ground_samples"]
        self._reinit_after = params["baro.reinit_after"]
        self._fail_after = params["baro.fail_after"]
        self._prom_tries = params["baro.prom_tries"]
        self._stuck_us = params["baro.stuck_ms"] * 1000
        retry_min, retry_max = params["baro.retry_min_us"], params["baro.retry_max_us"]
        if retry_min > retry_max:
            raise ValueError(
                f"parameter baro.retry_min_us ({retry_min}) is above baro.retry_max_us "
                f"({retry_max})"
            )
        self._backoff = Backoff(retry_min, retry_max)
        self.stats: Counter[str] = Counter()
        self.restart()

    @property
    def conversion_us(self) -> int:
        """How long the driver waits for one conversion (the OSR's maximum)."""
        return self._conv_us

    def restart(self) -> None:
        """Start again from scratch (as after a power cycle): reset, PROM, ground reference."""
        self.health = Health.INIT
        self.prom: tuple[int, ...] | None = None
        self.ground_pa_q8: int | None = None
        self._alt: AltitudeTable | None = None
        self._ground_sum = 0
        self._ground_count = 0
        self.seq = 0
        self.t_us = 0
        self.z = 0
        self.pressure_pa = 0
        self.temperature_centi_c = 0
        self._prom_failures = 0
        self._errors = 0
        self._prom_words = [0] * 8
        self._prom_index = 0
        self._d2 = 0
        self._d1_last = -1
        self._d1_since = 0
        self._reading_d2 = True
        self._left = 0
        self._conv_start = 0
        self._backoff.succeeded()
        self._state = _RESET
        self._due_us = 0

    def update(self, now_us: int) -> None:
        """Advance the state machine; does nothing (one comparison) until something is due."""
        if now_us < self._due_us:
            return
        try:
            state = self._state
            if state == _READ:
                self._read_adc(now_us)
            elif state == _START:
                self._start(now_us)
            elif state == _PROM:
                self._read_prom(now_us)
            elif state == _RESET:
                self._reset(now_us)
        except I2cNack:
            self.stats["nack"] += 1
            self._failed(now_us)
        except I2cBusStuck:
            self.stats["bus_stuck"] += 1
            self._failed(now_us)
        except HalError:
            self.stats["bus_error"] += 1
            self._failed(now_us)

    # -- states --

    def _reset(self, now: int) -> None:
        self._bus.transfer(self._addr, _RESET_CMD, 0)
        self._bus_ok()
        self._prom_index = 0
        self._reading_d2 = True  # a temperature first: a pressure needs one
        self._state = _PROM
        self._due_us = now + RESET_TIME_US

    def _read_prom(self, now: int) -> None:
        n = self._prom_index
        data = self._bus.transfer(self._addr, _PROM_CMDS[n], 2)
        self._bus_ok()
        if len(data) != 2:
            self.stats["short_read"] += 1
            self._failed(now)
            return
        self._prom_words[n] = (data[0] << 8) | data[1]
        if n < 7:
            self._prom_index = n + 1
            return
        words = self._prom_words
        if prom_valid(words):
            self.prom = tuple(words)
            self._prom_failures = 0
            self._state = _START
            return
        blank = all(w == words[0] for w in words) and words[0] in (0, 0xFFFF)
        self.stats["prom_blank" if blank else "prom_crc"] += 1
        self._prom_failures += 1
        if self._prom_failures >= self._prom_tries:
            self.prom = None
            self.health = Health.FAILED
            self._state = _DEAD
            self._due_us = _NEVER
        else:
            self._state = _RESET

    def _start(self, now: int) -> None:
        self._bus.transfer(self._addr, self._cmd_d2 if self._reading_d2 else self._cmd_d1, 0)
        self._bus_ok()
        self._conv_start = now
        self._state = _READ
        self._due_us = now + self._conv_us

    def _read_adc(self, now: int) -> None:
        data = self._bus.transfer(self._addr, _ADC_READ_CMD, 3)
        self._bus_ok()
        self._state = _START
        self._due_us = self._conv_start + self._interval
        if len(data) != 3:
            self.stats["short_read"] += 1
            self._failed(now)
            return
        raw = (data[0] << 16) | (data[1] << 8) | data[2]
        if raw == ADC_NOT_READY:
            self.stats["adc_not_ready"] += 1
            self._failed(now)
            return
        if raw == ADC_STUCK_HIGH:
            self.stats["adc_stuck_high"] += 1
            self._failed(now)
            return
        if self._reading_d2:
            self._d2 = raw
            self._reading_d2 = False
            self._left = self._ratio
            return
        p, temp = compensate(self.prom, raw, self._d2)  # type: ignore[arg-type]
        if not (PRESSURE_MIN_PA <= p <= PRESSURE_MAX_PA and TEMP_MIN <= temp <= TEMP_MAX):
            self.stats["implausible"] += 1
            self._reading_d2 = True  # the temperature may be the bad one: take a new one
            self._failed(now)
            return
        self._left -= 1
        if self._left <= 0:
            self._reading_d2 = True
        if raw != self._d1_last:
            self._d1_last, self._d1_since = raw, now
        elif now - self._d1_since >= self._stuck_us:
            # a 24-bit pressure conversion repeating itself bit for bit for seconds is not a
            # still atmosphere but a frozen chip (ArduPilot's "data change" timeout)
            self.stats["stuck"] += 1
            self.health = Health.FAILED
            return
        self._errors = 0
        if self._alt is None:
            self._ground_sum += p
            self._ground_count += 1
            if self._ground_count < self._ground_n:
                self.health = Health.INIT
                return
            self.ground_pa_q8 = (self._ground_sum << 8) // self._ground_count
            self._alt = AltitudeTable(self.ground_pa_q8)
        self.pressure_pa = p
        self.temperature_centi_c = temp
        self.z = fx.sat(-self._alt.height_q16(p))
        self.t_us = now
        self.seq += 1
        self.health = Health.OK

    # -- failures --

    def _bus_ok(self) -> None:
        if self._backoff.failures:
            self._backoff.succeeded()

    def _failed(self, now: int) -> None:
        self._errors += 1
        self._d1_last = -1  # a frozen chip is judged on an unbroken run of good conversions
        backoff = self._backoff
        backoff.failed(now)
        due = backoff.next_us
        if self._state == _START:  # the chip may have started it: let that conversion end
            due = max(due, now + self._conv_us)
        elif self._state == _READ:  # the result is lost: convert again
            self._state = _START
        self._due_us = due
        if self._errors >= self._fail_after:
            self.health = Health.FAILED
        elif self.health == Health.OK:
            self.health = Health.DEGRADED
        if self._errors % self._reinit_after == 0:
            self.stats["reinit"] += 1
            self._state = _RESET
