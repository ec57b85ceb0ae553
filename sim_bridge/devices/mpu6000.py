"""The flight controller's IMU: an MPU6000 at ±2000 °/s and ±16 g, sampled every tick.

The virtual F411 (``sim_bridge.fc.virtual_f411``) reads it the way Betaflight reads its gyro
and accelerometer: int16 readings in Betaflight's body frame, 16.4 LSB per °/s and 2048 LSB/g
(InvenSense MPU-6000 register map, FS_SEL = 3, AFS_SEL = 3). The values are the plant's truth
with the noise and delay of thesis table 4.1, as the value-level ``NoisySensors`` draws them.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence

import numpy as np

from sim_bridge.devices.sensor_models import GaussianStream, NoisySensors

__all__ = ["Mpu6000"]

_DEG = math.pi / 180.0
_floor = math.floor


def _sat16(v: int) -> int:
    return -32768 if v < -32768 else 32767 if v > 32767 else v


class Mpu6000:
    """An MPU6000 at ±2000 °/s and ±16 g, read every tick: delayed, noisy, quantised truth.

    ``sample(rates_frd, specific_force_frd)`` takes the plant's body rates (rad/s) and
    specific force (m/s²) in FRD; ``gyro`` and ``acc`` are then the chip's int16 readings in
    Betaflight's body frame (X forward, Y left, Z up): gyro = (p, −q, −r)·16.4 LSB per °/s,
    acc = (f_x, −f_y, −f_z)·2048 LSB/g. Noise amplitudes and delays are thesis table 4.1
    (``NoisySensors``); amplitude = 2σ, times ``noise_scale``.

    The noise is the sequence ``GaussianStream(seed).three()`` gives when drawn gyro, acc,
    gyro, acc…, prepared a block at a time: blocks of ``GaussianStream.BLOCK`` standard
    normal samples, each block's last ``BLOCK % 3`` samples dropped (``three`` refills when
    fewer than three are left), then scaled by σ in numpy (the same IEEE products as the
    per-sample ``σ·n``).
    """

    GYRO_LSB_PER_DPS = 16.4
    ACC_LSB_PER_G = 2048
    STANDARD_GRAVITY = 9.80665  # m/s² per g of the chip's scale

    __slots__ = ("_acc_line", "_carry", "_gyro_line", "_i", "_k_acc", "_k_gyro", "_noise",
                 "_rng", "_sigma", "acc", "gyro")  # fmt: skip

    def __init__(self, seed: int = 0, noise_scale: float = 1.0, tick_us: int = 1000) -> None:
        self._rng = np.random.default_rng(seed)  # GaussianStream(seed)'s generator
        sg = 0.5 * noise_scale * NoisySensors.GYRO_AMPLITUDE
        sa = 0.5 * noise_scale * NoisySensors.ACC_AMPLITUDE
        self._sigma = np.array([sg, sg, sg, sa, sa, sa])
        self._noise: list[float] = []  # σ·n, six a sample: gyro x y z, acc x y z
        self._i = 0
        self._carry = np.empty(0)  # a gyro triplet left over from the last block
        gyro_delay = round(NoisySensors.GYRO_DELAY_MS * 1000 / tick_us)
        acc_delay = round(NoisySensors.ACC_DELAY_MS * 1000 / tick_us)
        self._gyro_line: deque[Sequence[float]] = deque(maxlen=gyro_delay + 1)
        self._acc_line: deque[Sequence[float]] = deque(maxlen=acc_delay + 1)
        self._k_gyro = self.GYRO_LSB_PER_DPS / _DEG
        self._k_acc = self.ACC_LSB_PER_G / self.STANDARD_GRAVITY
        self.gyro = (0, 0, 0)
        self.acc = (0, 0, self.ACC_LSB_PER_G)

    def _refill(self) -> list[float]:
        block = GaussianStream.BLOCK
        draws = np.concatenate((self._carry, self._rng.standard_normal(block)[: block - block % 3]))
        whole = len(draws) // 6 * 6
        self._carry = draws[whole:]
        self._noise = (draws[:whole].reshape(-1, 6) * self._sigma).ravel().tolist()
        return self._noise

    def sample(self, rates: Sequence[float], specific_force: Sequence[float]) -> None:
        """One reading from the truth of this tick (the chip returns the delayed one)."""
        gl, al = self._gyro_line, self._acc_line
        rates, specific_force = tuple(rates), tuple(specific_force)  # the caller may reuse them
        if not gl:  # power-up: the delay lines start full of the first state
            gl.extend([rates] * gl.maxlen)
            al.extend([specific_force] * al.maxlen)
        gl.append(rates)
        al.append(specific_force)
        p, q, r = gl[0]
        fx_, fy, fz = al[0]
        nz, i = self._noise, self._i
        if i == len(nz):
            nz, i = self._refill(), 0
        self._i = i + 6
        floor, k = _floor, self._k_gyro
        g0 = floor((p + nz[i]) * k + 0.5)
        g1 = floor(-(q + nz[i + 1]) * k + 0.5)
        g2 = floor(-(r + nz[i + 2]) * k + 0.5)
        k = self._k_acc
        a0 = floor((fx_ + nz[i + 3]) * k + 0.5)
        a1 = floor(-(fy + nz[i + 4]) * k + 0.5)
        a2 = floor(-(fz + nz[i + 5]) * k + 0.5)
        if -32768 <= g0 <= 32767 and -32768 <= g1 <= 32767 and -32768 <= g2 <= 32767:
            self.gyro = (g0, g1, g2)
        else:
            self.gyro = (_sat16(g0), _sat16(g1), _sat16(g2))
        if -32768 <= a0 <= 32767 and -32768 <= a1 <= 32767 and -32768 <= a2 <= 32767:
            self.acc = (a0, a1, a2)
        else:
            self.acc = (_sat16(a0), _sat16(a1), _sat16(a2))
