"""A virtual IST8310 magnetometer: its register file answering I2C from a truth source.

Written from the chip side of the datasheet facts in sensors.md §2 (nothing shared with the
driver). What the chip does:

- **Transactions.** The first byte written sets the register pointer; further written bytes
  go to consecutive registers; a read returns consecutive registers from the pointer
  (auto-increment). Writes to read-only registers (WAI, STAT1, data, STAT2, TEMP) and to
  registers this model does not know are ignored.
- **Registers.** WAI (0x00) reads ``who_am_i`` (0x10; settable for tests). STAT1 (0x02) bit 0
  DRDY, bit 1 DOR. Data 0x03..0x08: X, Y, Z int16 little-endian. STAT2 (0x09) reads 0 (its
  interrupt features are not modelled). CNTL1 (0x0A): 0x01 starts a single measurement and
  reads 0x01 until it completes, then 0x00 (stand-by); a trigger during a measurement starts
  it again; other mode codes (the undocumented continuous rates) are stored but measure
  nothing. CNTL2 (0x0B): SRST (bit 0) runs the power-on reset; DREN/DRP are stored. STR
  (0x0C), CNTL3 (0x0D), TCCNTL (0x40), AVGCNTL (0x41), PDCNTL (0x42) are read/write. TEMPL/H
  (0x1C/0x1D): the air temperature in a model scale of 0.01 °C per count (the real scale is
  documented nowhere, sensors.md §2.2).
- **Power-on / soft reset.** Every register returns to its power-on value (0x00; the
  datasheet's defaults are not public, and drivers write what they need), a measurement in
  progress is dropped, and CNTL2 reads SRST = 1 for ``reset_time_us`` (5 ms here; the
  datasheet's maximum is 50 ms); writes are ignored until then.
- **Timing.** A measurement takes 125 µs per conversion, 2·N_xz + N_y conversions for the
  AVGCNTL averages N (6 ms with 16 averages: the datasheet's "wait at least 6 ms", ODRmax
  166 Hz; only that point is published, the scaling with N is this model's assumption),
  plus ``extra_meas_us`` (a slow chip, for tests). DRDY is set when it completes; a
  measurement that completes while DRDY is still set (a trigger before the last data was
  read) sets DOR as well. A read that includes any data register clears DRDY and DOR.
- **Field.** The Earth's field from the truth's ``field_body()`` (the ``World``'s strength,
  inclination and declination, rotated by the truth attitude), optionally distorted as the
  airframe would, b' = S·b + h (soft iron S, hard iron h, body frame), then into the chip's
  frame by ``mounting``, plus ``magnet_ut`` (a field at the chip, chip frame, for
  saturation tests), plus noise.
- **Chip frame.** The IST8310 measures along its package axes +x, +y and +z *up* (PX4's
  statement of the sensor frame): a left-handed triad. Mounted top side up with x forward on
  an FRD body, it reads (b_x, b_y, −b_z). :func:`mounting_matrix` builds the matrix for a
  chip rotated on the airframe.
- **Noise.** Gaussian, per axis, with a 2σ amplitude ``noise_ut`` (the thesis' convention,
  §4.2.2) for 16 averages, growing as √(16/N) with fewer averages. No public source gives
  the IST8310's noise; 0.6 µT (σ = 0.3 µT, one count of the 14-bit output) is chosen, the
  order of the noise floor of the HMC5883L class of compass it replaces (2 mG = 0.2 µT).
- **Output codes.** 0.3 µT/LSB in 14-bit mode (sign-extended into int16, codes −8192..8191),
  100/1320 µT/LSB for an axis whose CNTL3 16-bit bit (4/5/6 for X/Y/Z) is set (codes
  −32768..32767). A field beyond the rated range (X, Y ±1600 µT, Z ±2500 µT) is held at the
  range limit (the sensing saturates), then at the code limit.

Deterministic given ``seed`` and the sequence of transactions.
"""

from __future__ import annotations

import math
import random
from collections.abc import Sequence

from sim_bridge.world.environment import rotation_body_to_ned
from sim_bridge.world.truth import Truth, TruthSample

__all__ = ["DEFAULT_MOUNTING", "Ist8310Chip", "mounting_matrix"]

_WAI = 0x00
_STAT1 = 0x02
_DATA0 = 0x03
_DATA_LAST = 0x08
_CNTL1 = 0x0A
_CNTL2 = 0x0B
_CNTL3 = 0x0D
_TEMPL = 0x1C
_TEMPH = 0x1D
_AVGCNTL = 0x41

_DRDY = 0x01
_DOR = 0x02
_SRST = 0x01
_WRITABLE = frozenset((0x0A, 0x0B, 0x0C, 0x0D, 0x40, 0x41, 0x42))

_CONVERSION_US = 125
_RANGE_UT = (1600.0, 1600.0, 2500.0)
_LSB_14BIT_UT = 0.3
_LSB_16BIT_UT = 100.0 / 1320.0
_CNTL3_BITS = (0x10, 0x20, 0x40)

Matrix = Sequence[Sequence[float]]

DEFAULT_MOUNTING: tuple[tuple[float, float, float], ...] = (
    (1.0, 0.0, 0.0),
    (0.0, 1.0, 0.0),
    (0.0, 0.0, -1.0),
)
"""Chip reading per body field component: top side up, package x along body forward."""


def mounting_matrix(
    roll_deg: float = 0.0, pitch_deg: float = 0.0, yaw_deg: float = 0.0
) -> tuple[tuple[float, float, float], ...]:
    """The chip-from-body matrix of a chip whose package (x, y, z down) is rotated by these
    ZYX angles from the body axes, e.g. ``yaw_deg=90``: package x along body right;
    ``roll_deg=180``: upside down. The chip's z axis points out of its top (up), hence the
    last row's sign."""
    r = rotation_body_to_ned(math.radians(roll_deg), math.radians(pitch_deg), math.radians(yaw_deg))
    # package-from-body is Rᵀ; the chip reads package (x, y, −z)
    rows = [[r[j][i] for j in range(3)] for i in range(3)]
    rows[2] = [-v for v in rows[2]]
    return tuple(tuple(round(v, 15) + 0.0 for v in row) for row in rows)  # type: ignore[return-value]


def _mat_vec(m: Matrix, v: Sequence[float]) -> tuple[float, float, float]:
    return (
        m[0][0] * v[0] + m[0][1] * v[1] + m[0][2] * v[2],
        m[1][0] * v[0] + m[1][1] * v[1] + m[1][2] * v[2],
        m[2][0] * v[0] + m[2][1] * v[1] + m[2][2] * v[2],
    )


def _averages(code: int) -> int:
    return 1 << min(code & 0x07, 4)  # 000 none … 100 ×16; reserved codes taken as ×16


class Ist8310Chip:
    """The chip at ``address`` on a ``VirtualI2cBus`` (see the module doc).

    Fault hooks for tests: ``who_am_i``; ``magnet_ut`` (µT added in the chip frame);
    ``extra_meas_us`` (measurement slower than the datasheet's); ``ignore_triggers`` (the
    next n single-measurement triggers are lost); :meth:`poke` (overwrite a register);
    :meth:`brownout` (a supply glitch: power-on values at once). Counters: ``triggers``,
    ``measurements``.
    """

    def __init__(
        self,
        truth: Truth,
        *,
        address: int = 0x0E,
        seed: int = 0,
        noise_ut: float = 0.6,
        who_am_i: int = 0x10,
        reset_time_us: int = 5_000,
        mounting: Matrix = DEFAULT_MOUNTING,
        hard_iron_ut: Sequence[float] = (0.0, 0.0, 0.0),
        soft_iron: Matrix | None = None,
    ) -> None:
        if noise_ut < 0:
            raise ValueError(f"IST8310 noise amplitude {noise_ut!r} µT must be >= 0")
        self.address = address
        self.truth = truth
        self.noise_ut = noise_ut
        self.who_am_i = who_am_i
        self.reset_time_us = reset_time_us
        self.mounting = tuple(tuple(float(v) for v in row) for row in mounting)
        self.hard_iron_ut = tuple(float(v) for v in hard_iron_ut)
        self.soft_iron = (
            None if soft_iron is None else tuple(tuple(float(v) for v in r) for r in soft_iron)
        )
        self.magnet_ut = (0.0, 0.0, 0.0)
        self.extra_meas_us = 0
        self.ignore_triggers = 0
        self.triggers = 0
        self.measurements = 0
        self._rng = random.Random(seed)
        self._regs = bytearray(256)
        self._ptr = 0
        self._done_at: int | None = None  # completion time of the measurement running
        self._reset_until = -1

    # -- test access -----------------------------------------------------------------------

    def peek(self, reg: int) -> int:
        """A register's content as the chip holds it (no side effects)."""
        return self.who_am_i if reg == _WAI else self._regs[reg]

    def poke(self, reg: int, value: int) -> None:
        """Overwrite a register behind the driver's back (corruption tests)."""
        self._regs[reg] = value & 0xFF

    def brownout(self, now_us: int) -> None:
        """A supply glitch: the chip restarts as at power-on (no SRST visible)."""
        self._power_on_reset(now_us, show_srst=False)

    def measurement_time_us(self) -> int:
        """How long a single measurement takes with the current AVGCNTL."""
        avg = self._regs[_AVGCNTL]
        n_xz, n_y = _averages(avg), _averages(avg >> 3)
        return _CONVERSION_US * (2 * n_xz + n_y) + self.extra_meas_us

    # -- the bus side ----------------------------------------------------------------------

    def i2c_transfer(self, write: bytes, read_len: int, now_us: int) -> bytes:
        self._advance(now_us)
        if write:
            self._ptr = write[0]
            for value in write[1:]:
                self._write(self._ptr, value, now_us)
                self._ptr = (self._ptr + 1) & 0xFF
        if not read_len:
            return b""
        ptr = self._ptr
        end = ptr + read_len
        if ptr > _WAI and end <= 0x100:
            # the loop below's common case (no WHO_AM_I, no wrap-around): one slice
            out = bytes(self._regs[ptr:end])
            data_read = ptr <= _DATA_LAST and end > _DATA0
            self._ptr = end & 0xFF
        else:
            buf = bytearray(read_len)
            data_read = False
            for i in range(read_len):
                buf[i] = self.who_am_i if ptr == _WAI else self._regs[ptr]
                if _DATA0 <= ptr <= _DATA_LAST:
                    data_read = True
                ptr = (ptr + 1) & 0xFF
            self._ptr = ptr
            out = bytes(buf)
        if data_read:
            self._regs[_STAT1] &= ~(_DRDY | _DOR) & 0xFF
        return out

    # -- internals -------------------------------------------------------------------------

    def _advance(self, now: int) -> None:
        if self._reset_until >= 0 and now >= self._reset_until:
            self._reset_until = -1
            self._regs[_CNTL2] &= ~_SRST & 0xFF
        if self._done_at is not None and now >= self._done_at:
            done = self._done_at
            self._done_at = None
            self._complete(done)

    def _write(self, reg: int, value: int, now: int) -> None:
        if self._reset_until >= 0 or reg not in _WRITABLE:
            return
        if reg == _CNTL2:
            self._regs[_CNTL2] = value & 0x0C
            if value & _SRST:
                self._power_on_reset(now, show_srst=True)
            return
        self._regs[reg] = value
        if reg == _CNTL1:
            self._regs[_CNTL1] = value & 0x0F
            if value & 0x0F == 0x01:
                self.triggers += 1
                if self.ignore_triggers > 0:
                    self.ignore_triggers -= 1
                    self._regs[_CNTL1] = 0
                    return
                self._done_at = now + self.measurement_time_us()
            else:
                self._done_at = None

    def _power_on_reset(self, now: int, *, show_srst: bool) -> None:
        self._regs[:] = bytes(256)
        self._done_at = None
        self._ptr = 0
        if show_srst:
            self._regs[_CNTL2] = _SRST
            self._reset_until = now + self.reset_time_us
        else:
            self._reset_until = -1

    def _complete(self, t_us: int) -> None:
        self.measurements += 1
        regs = self._regs
        sample = self.truth.sample(t_us)
        if type(sample) is TruthSample:
            # TruthSample.field_body() with each component's three products summed from a
            # tuple rather than a generator (the same sum of the same floats, faster)
            r = rotation_body_to_ned(*sample.attitude)
            m = sample.world.magnetic_field_ned()
            b = (
                sum((r[0][0] * m[0], r[1][0] * m[1], r[2][0] * m[2])),
                sum((r[0][1] * m[0], r[1][1] * m[1], r[2][1] * m[2])),
                sum((r[0][2] * m[0], r[1][2] * m[1], r[2][2] * m[2])),
            )
        else:
            b = sample.field_body()
        if self.soft_iron is not None:
            b = _mat_vec(self.soft_iron, b)
        h = self.hard_iron_ut
        b = (b[0] + h[0], b[1] + h[1], b[2] + h[2])
        chip = _mat_vec(self.mounting, b)
        avg = regs[_AVGCNTL]
        n_axis = (_averages(avg), _averages(avg >> 3), _averages(avg))
        cntl3 = regs[_CNTL3]
        for axis in range(3):
            sigma = 0.5 * self.noise_ut * math.sqrt(16 / n_axis[axis])
            v = chip[axis] + self.magnet_ut[axis] + self._rng.gauss(0.0, sigma)
            limit = _RANGE_UT[axis]
            v = min(max(v, -limit), limit)
            if cntl3 & _CNTL3_BITS[axis]:
                counts = min(max(math.floor(v / _LSB_16BIT_UT + 0.5), -32768), 32767)
            else:
                counts = min(max(math.floor(v / _LSB_14BIT_UT + 0.5), -8192), 8191)
            counts &= 0xFFFF
            regs[_DATA0 + 2 * axis] = counts & 0xFF
            regs[_DATA0 + 2 * axis + 1] = counts >> 8
        temp = round(sample.world.temperature_c(sample.alt_msl_m) * 100) & 0xFFFF
        regs[_TEMPL], regs[_TEMPH] = temp & 0xFF, temp >> 8
        if regs[_STAT1] & _DRDY:  # the last result was never read: overrun
            regs[_STAT1] |= _DOR
        regs[_STAT1] |= _DRDY
        regs[_CNTL1] = 0x00  # back to stand-by
