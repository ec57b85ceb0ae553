"""A virtual MS5611-01BA03 barometer: the chip side of its I2C protocol, from the datasheet.

Written from the chip's side of ``shared/reference/sensors.md`` §1, sharing nothing with the
driver (``firmware_ref.drivers.ms5611``): its own CRC-4 and its own (inverse) compensation.

What the chip does
------------------
- Address 0x77 with CSB low, 0x76 with CSB high (address byte ``1110 11C x``, C = not CSB).
- Commands are single bytes (§1.2). A write of more than one byte, or an unknown command,
  is not acknowledged (NACK).
- Power-up and reset: until the first RESET (0x1E), and for ``RESET_RELOAD_US`` = 2.8 ms after
  each one while the PROM reloads, the chip NACKs every transaction. The datasheet says the
  reset "shall be sent once after power-on to make sure that the calibration PROM gets
  loaded" and gives the 2.8 ms, but not what the bus sees meanwhile; refusing (NACK) is what
  ArduPilot's SITL model does (commands while not running fail) and it makes a driver that
  skips the reset or its wait fail visibly instead of reading a blank PROM.
- PROM read 0xA0 + 2n: the next read returns word n, MSB first.
- Convert D1 0x40|osr / D2 0x50|osr: the conversion takes the OSR's *typical* time of §1.3
  (``timing="typ"``; ``"min"``/``"max"`` and ``conversion_scale`` for timing tests); the
  result reflects the truth at the end of the conversion minus the sensor delay.
- ADC read 0x00: the next read returns the 24-bit result, MSB first, and consumes it. It is 0
  if no conversion was started (``empty_read``) or if the conversion is still running
  (``early_read``); per the datasheet such an early read does not stop the conversion but
  its final result is wrong ("spoiled").
- Any command sent while a conversion runs spoils it (§1.2: "a command sent during a
  conversion also corrupts the result"); a conversion command is then not started, the
  running one goes on. A spoiled result is the true code XOR a non-zero random 24-bit
  pattern (the datasheet only says "wrong").
- A read transaction without a preceding read command in it returns the bytes latched by
  the last command (nothing, i.e. zeros, after a reset or a conversion command).

Physics
-------
Pressure is the ICAO atmosphere (``World.pressure_pa``) at the truth's altitude plus
Gaussian noise with 2σ = ``noise_m`` (thesis table 4.1: 0.15 m, §4.2.2: amplitude = 2σ),
drawn once per pressure conversion, at the truth ``delay_us`` (table 4.1: 10 ms) earlier.
Temperature is ``temperature_c`` or, if None, the world's air temperature at that altitude.

The raw codes are found by inverting the datasheet compensation (§1.6, §1.7) as the host
will compute it. D2: dT from TEMP, in closed form (first order above 20 °C; below it the
quadratic TEMP = 2000 + dT·C6/2^23 − dT²/2^31), D2 = dT + C5·2^8. D1: OFF and SENS with their
second-order terms at that D2, then D1 from P = (D1·SENS/2^21 − OFF)/2^15. The datasheet's
integer formulas (each 2^n division rounding down) make TEMP(D2) and P(D1) staircases; from
the closed-form guess a bracketed binary search puts each code in the middle of the step
that gives the rounded truth (a D1 count moves P by ≈ 0.02 Pa, a D2 count TEMP by ≈ 0.003
LSB, so the steps are 50 and 300 counts wide; a TEMP value the two floors skip together
gets the nearer neighbour). A host that computes as the datasheet does (divisions by 2^n
as floor shifts) therefore recovers pressure and temperature within one LSB. The physics
uses the factory PROM even when the PROM is corrupted.

Fault hooks for tests: ``corrupt_prom``, ``drop_conversions``, ``stick_high``; bus faults
(NACK, stuck bus) belong to ``VirtualI2cBus``.
"""

from __future__ import annotations

import math
import random
from collections import Counter
from collections.abc import Callable, Sequence

from firmware_ref.hal import I2cNack
from sim_bridge.world.truth import Truth

__all__ = [
    "CONVERSION_TIME_US",
    "DATASHEET_COEFFICIENTS",
    "RESET_RELOAD_US",
    "Ms5611Chip",
    "prom_crc4",
]

DATASHEET_COEFFICIENTS = (40127, 36924, 23317, 23282, 33464, 28312)  # C1..C6 (§1.8)
CONVERSION_TIME_US = {  # OSR: (min, typ, max) µs, §1.3
    256: (480, 540, 600),
    512: (950, 1060, 1170),
    1024: (1880, 2080, 2280),
    2048: (3720, 4130, 4540),
    4096: (7400, 8220, 9040),
}
RESET_RELOAD_US = 2800
_OSR_OF_BITS = {0x0: 256, 0x2: 512, 0x4: 1024, 0x6: 2048, 0x8: 4096}
_TIMING = {"min": 0, "typ": 1, "max": 2}
_CACHE_MAX = 4096  # entries of a code cache (cleared when full: a cache only saves time)
_CODE_MAX = (1 << 24) - 2  # 0 and 0xFFFFFF look like faults to a host: never produce them


def prom_crc4(words: Sequence[int]) -> int:
    """CRC-4 of AN520 over the 16 PROM bytes, MSB first, with the CRC byte (word 7's low
    byte) taken as zero; polynomial x^4 + x + 1 in the top nibble of a 16-bit remainder."""
    stream = bytearray()
    for index, word in enumerate(words):
        stream += (word & (0xFF00 if index == 7 else 0xFFFF)).to_bytes(2, "big")
    remainder = 0
    for byte in stream:
        remainder ^= byte
        for _ in range(8):
            carry = remainder & 0x8000
            remainder = (remainder << 1) & 0xFFFF
            if carry:
                remainder ^= 0x3000
    return remainder >> 12


class Ms5611Chip:
    """A virtual MS5611 on a ``VirtualI2cBus`` (see the module docstring).

    ``prom``: 6 coefficients C1..C6 (word 0 = 0, word 7 = serial byte 0x4E and a valid
    CRC) or 8 raw words taken as they are (a real dump, a bad CRC). ``stats`` counts what the
    chip saw: reset, prom_read, convert_d1, convert_d2, adc_read, early_read, empty_read,
    spoiled, dropped, nack_busy, nack_bad_command. ``last_conversion`` maps "D1"/"D2" to
    (truth time µs, true pressure Pa, true temperature °C) of the latest finished one.
    """

    def __init__(
        self,
        truth: Truth,
        *,
        seed: int = 0,
        csb: int = 0,
        prom: Sequence[int] | None = None,
        noise_m: float = 0.15,
        delay_us: int = 10_000,
        temperature_c: float | None = None,
        timing: str = "typ",
        conversion_scale: float = 1.0,
    ) -> None:
        if csb not in (0, 1):
            raise ValueError(f"CSB must be 0 or 1, got {csb!r}")
        if timing not in _TIMING:
            raise ValueError(f"timing {timing!r}: expected 'min', 'typ' or 'max'")
        if not conversion_scale > 0:
            raise ValueError(f"conversion_scale {conversion_scale!r} must be positive")
        if noise_m < 0 or delay_us < 0:
            raise ValueError(f"noise {noise_m!r} m and delay {delay_us!r} µs must be >= 0")
        words = list(DATASHEET_COEFFICIENTS if prom is None else prom)
        if len(words) == 6:
            words = [0x0000, *words, 0x4E00]
            words[7] |= prom_crc4(words)
        if len(words) != 8 or any(not 0 <= w <= 0xFFFF for w in words):
            raise ValueError(f"PROM {prom!r}: expected 6 coefficients or 8 words of 16 bits")
        self.address = 0x77 if csb == 0 else 0x76
        self.truth = truth
        self._d2_cache: dict[int, int] = {}  # TEMP (0.01 °C) → the D2 code mid-step
        self._d1_terms: dict[int, tuple[int, int, int]] = {}  # D2 → _terms(D2)
        self._d1_cache: dict[tuple[int, int], int] = {}  # (P in Pa, D2) → the D1 code mid-step
        self.noise_m = noise_m
        self.delay_us = delay_us
        self.temperature_c = temperature_c
        self.stats: Counter[str] = Counter()
        self._rng = random.Random(seed)
        self._factory = tuple(words)  # what the silicon is calibrated by
        self._prom = list(words)  # the PROM as stored and read out
        self._glitches: dict[int, list[int]] = {}  # word: [value, reads left]
        self._conv_times = {
            osr: max(1, round(times[_TIMING[timing]] * conversion_scale))
            for osr, times in CONVERSION_TIME_US.items()
        }
        self._ready_us: int | None = None  # None: never reset since power-up
        self._conv: tuple[str, int, int] | None = None  # (kind, start, end) while running
        self._spoiled = False
        self._result: int | None = None  # a finished conversion's code, until read
        self._out = b""
        self._drop = 0
        self._stick_high = 0
        self.last_conversion: dict[str, tuple[int, float, float]] = {}

    # -- fault hooks --

    def corrupt_prom(self, word: int, value: int, *, times: int | None = None) -> None:
        """Make PROM word ``word`` read as ``value``: for good (``times`` None: the stored
        PROM is damaged) or for the next ``times`` reads of it only (read errors, as the
        too-fast SPI clock of PX4#18790 gave)."""
        if not 0 <= word <= 7 or not 0 <= value <= 0xFFFF:
            raise ValueError(f"PROM word {word!r} = {value!r}: expected 0..7 and 16 bits")
        if times is None:
            self._prom[word] = value
        else:
            self._glitches[word] = [value, times]

    def drop_conversions(self, n: int = 1) -> None:
        """The next ``n`` conversion commands are acknowledged but not executed."""
        self._drop += n

    def stick_high(self, n: int = 1) -> None:
        """The next ``n`` ADC reads return 0xFFFFFF (the data line left high)."""
        self._stick_high += n

    # -- the bus side --

    def conversion_time_us(self, osr: int) -> int:
        return self._conv_times[osr]

    def i2c_transfer(self, write: bytes, read_len: int, now_us: int) -> bytes:
        self._settle(now_us)
        cold = self._ready_us is None
        if (cold or now_us < self._ready_us) and not (cold and write[:1] == b"\x1e"):
            self.stats["nack_busy"] += 1
            raise I2cNack("MS5611 busy: not reset since power-up, or reloading its PROM")
        if len(write) > 1:
            self.stats["nack_bad_command"] += 1
            raise I2cNack(f"MS5611: {len(write)}-byte write, commands are one byte")
        if write:
            self._command(write[0], now_us)
        if not read_len:
            return b""
        return (self._out + bytes(read_len))[:read_len]

    def _command(self, cmd: int, now: int) -> None:
        if cmd == 0x1E:
            self.stats["reset"] += 1
            self._conv = None
            self._result = None
            self._spoiled = False
            self._out = b""
            self._ready_us = now + RESET_RELOAD_US
            return
        is_prom = 0xA0 <= cmd <= 0xAE and cmd % 2 == 0
        is_convert = (cmd & 0xE0) == 0x40 and (cmd & 0x0F) in _OSR_OF_BITS
        if not (is_prom or is_convert or cmd == 0x00):
            self.stats["nack_bad_command"] += 1
            raise I2cNack(f"MS5611: unknown command 0x{cmd:02X}")
        if self._conv is not None:
            self._spoiled = True
            self.stats["spoiled"] += 1
        if cmd == 0x00:
            self.stats["adc_read"] += 1
            if self._conv is not None:
                self.stats["early_read"] += 1
                code = 0
            elif self._result is None:
                self.stats["empty_read"] += 1
                code = 0
            elif self._stick_high:
                self._stick_high -= 1
                code = 0xFFFFFF
            else:
                code = self._result
            self._result = None
            self._out = code.to_bytes(3, "big")
        elif is_prom:
            self.stats["prom_read"] += 1
            n = (cmd - 0xA0) >> 1
            value = self._prom[n]
            glitch = self._glitches.get(n)
            if glitch:
                value = glitch[0]
                glitch[1] -= 1
                if glitch[1] <= 0:
                    del self._glitches[n]
            self._out = value.to_bytes(2, "big")
        else:
            kind = "D2" if cmd & 0x10 else "D1"
            self.stats["convert_" + kind.lower()] += 1
            self._out = b""
            if self._conv is not None:
                return  # busy: the running conversion goes on, now spoiled
            if self._drop:
                self._drop -= 1
                self.stats["dropped"] += 1
                return
            osr = _OSR_OF_BITS[cmd & 0x0F]
            self._result = None
            self._spoiled = False
            self._conv = (kind, now, now + self._conv_times[osr])

    def _settle(self, now: int) -> None:
        """Finish a conversion whose time is up."""
        conv = self._conv
        if conv is None or now < conv[2]:
            return
        kind, _start, end = conv
        self._conv = None
        code = self._measure(kind, end)
        if self._spoiled:
            code = (code ^ self._rng.randrange(1, 1 << 24)) & 0xFFFFFF
            self._spoiled = False
        self._result = code

    # -- physics --

    def _measure(self, kind: str, end_us: int) -> int:
        t = max(end_us - self.delay_us, 0)
        truth = self.truth.sample(t)
        alt = truth.alt_msl_m
        temp_c = (
            truth.world.temperature_c(alt) if self.temperature_c is None else self.temperature_c
        )
        if kind == "D1" and self.noise_m > 0:
            alt += self._rng.gauss(0.0, self.noise_m / 2)
        pressure = truth.world.pressure_pa(alt)
        d2 = self._d2_for(temp_c)
        self.last_conversion[kind] = (t, pressure, temp_c)
        return d2 if kind == "D2" else self._d1_for(pressure, d2)

    def _terms(self, d2: int) -> tuple[int, int, int]:
        """(TEMP, OFF, SENS) of the datasheet for a D2, second order included; each 2^n
        division rounds down (floor), as the datasheet's integer formulas are implemented."""
        _, c1, c2, c3, c4, c5, c6, _ = self._factory
        dt = d2 - c5 * 2**8
        temp = 2000 + (dt * c6) // 2**23
        off = c2 * 2**16 + (c4 * dt) // 2**7
        sens = c1 * 2**15 + (c3 * dt) // 2**8
        if temp < 2000:
            t2 = dt**2 // 2**31
            off2 = 5 * (temp - 2000) ** 2 // 2
            sens2 = 5 * (temp - 2000) ** 2 // 4
            if temp < -1500:
                off2 += 7 * (temp + 1500) ** 2
                sens2 += 11 * (temp + 1500) ** 2 // 2
            temp, off, sens = temp - t2, off - off2, sens - sens2
        return temp, off, sens

    def _d2_for(self, temp_c: float) -> int:
        want = round(temp_c * 100)
        cache = self._d2_cache
        d2 = cache.get(want)
        if d2 is None:
            d2 = self._d2_search(temp_c)
            if self._terms(d2)[0] == want:  # the mid-step code depends on ``want`` only
                cache[want] = d2
        return d2

    def _d2_search(self, temp_c: float) -> int:
        c5, c6 = self._factory[5], self._factory[6]
        target = temp_c * 100
        a = c6 / 2**23  # TEMP per count of dT (first order)
        b = 2.0**-31  # the second-order term T2 = dT²/2^31, below 20 °C
        k = target - 2000
        # first order: TEMP = 2000 + a·dT; below 20 °C TEMP = 2000 + a·dT − b·dT², whose
        # negative root of b·dT² − a·dT + k = 0 is 2k / (a + √(a² − 4bk))
        # (C6 = 0, no temperature sensitivity, is a PROM no real chip has)
        if c6 == 0:
            dt = 0.0
        elif k >= 0:
            dt = k / a
        else:
            dt = 2 * k / (a + math.sqrt(a * a - 4 * b * k))
        guess = round(dt) + c5 * 2**8
        # TEMP(D2) is a non-decreasing staircase (both floors step the same way): take the
        # middle of the step of the rounded target near the analytic root, so that a small
        # change of temperature does not move the host's result. Where the two floors step
        # at the same code a TEMP value is skipped; then the nearer neighbour (within 1 LSB).
        want = round(target)

        def temp(d: int) -> int:
            return self._terms(d)[0]

        first = _first_at_least(temp, want, guess, 4096)
        if temp(first) == want:
            d2 = (first + _first_at_least(temp, want + 1, first, 4096) - 1) // 2
        else:
            d2 = first if abs(temp(first) - target) <= abs(temp(first - 1) - target) else first - 1
        return min(max(d2, 1), _CODE_MAX)

    def _d1_for(self, pressure_pa: float, d2: int) -> int:
        terms = self._d1_terms.get(d2)
        if terms is None:
            if len(self._d1_terms) >= _CACHE_MAX:
                self._d1_terms.clear()
            terms = self._d1_terms[d2] = self._terms(d2)
        _, off, sens = terms
        if sens <= 0:
            return _CODE_MAX
        guess = round((pressure_pa * 2**15 + off) * 2**21 / sens)
        # The result is the middle of the step of round(P) in the non-decreasing staircase
        # P(D1): where the searches start (the guess) does not change it when both ends of
        # the step are found exactly within the searches' bounds, so it is then a function
        # of (round(P), D2) alone and kept.
        key = (round(pressure_pa), d2)
        cached = self._d1_cache.get(key)
        if cached is not None:
            return cached

        def pressure(d1: int) -> int:  # P = (D1·SENS/2^21 − OFF)/2^15, with floors
            return (d1 * sens // 2**21 - off) // 2**15

        # one D1 count moves P by SENS/2^36 ≈ 0.02 Pa: every pascal is reachable; the guess
        # is within a few counts (the floors), a step about 50 counts wide
        want = round(pressure_pa)
        first = _first_at_least(pressure, want, guess, 64)
        last = _first_at_least(pressure, want + 1, first, 64)
        d1 = (first + last - 1) // 2  # mid-step
        d1 = min(max(d1, 1), _CODE_MAX)
        bound = 1 << 26  # _first_at_least's
        if (-bound < first < bound and -bound < last < bound
                and pressure(first - 1) < want <= pressure(first)
                and pressure(last - 1) < want + 1 <= pressure(last)):  # fmt: skip
            if len(self._d1_cache) >= _CACHE_MAX:
                self._d1_cache.clear()
            self._d1_cache[key] = d1
        return d1


def _first_at_least(f: Callable[[int], int], want: int, guess: int, span: int) -> int:
    """The smallest x with f(x) >= want, for a non-decreasing f, searching outward from
    ``guess`` (the bracket doubles until it holds, within ±2^26: a code beyond is clamped)."""
    lo, hi = guess - span, guess + span
    while f(lo) >= want and lo > -(1 << 26):
        lo -= span
        span *= 2
    while f(hi) < want and hi < 1 << 26:
        hi += span
        span *= 2
    while hi - lo > 1:  # f(lo) < want <= f(hi), or a bound
        mid = (lo + hi) // 2
        if f(mid) >= want:
            hi = mid
        else:
            lo = mid
    return hi
