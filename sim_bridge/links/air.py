"""The simulated radio medium: ESP-NOW between any number of simulated ESP32s.

``Air`` is one shared medium in one process; ``air.radio(mac)`` gives a :class:`SimRadio`,
a ``firmware_ref.hal.Radio`` that behaves as ESP-IDF's ``esp_now.h`` does:

- **Peer table**: ``add_peer`` raises ``ESP_ERR_ESPNOW_EXIST`` for a peer already there and
  ``ESP_ERR_ESPNOW_FULL`` past ``ESP_NOW_MAX_TOTAL_PEER_NUM`` (20, broadcast included);
  ``del_peer`` ``ESP_ERR_ESPNOW_NOT_FOUND``. A peer's channel 0 means the radio's current
  channel; another channel must equal it at send time, else ``ESP_ERR_ESPNOW_CHAN``.
- **send**: ``ESP_ERR_ESPNOW_NOT_FOUND`` to a non-peer (the broadcast peer must be added
  too), ``ESP_ERR_ESPNOW_ARG`` above 250 bytes (1470 for an ESP-NOW v2.0 radio) or for a
  MAC that is not 6 bytes, ``ESP_ERR_ESPNOW_NO_MEM`` with :data:`TX_PENDING_LIMIT` sends
  still awaiting their callback, ``ESP_ERR_ESPNOW_NOT_INIT`` from a radio switched off.
- **Send callback** (:meth:`SimRadio.sent`): a broadcast always succeeds; a unicast succeeds
  only if an attempt reached the destination (the MAC-layer ACK). A lost unicast is retried
  by the MAC, up to ``unicast_attempts`` attempts in all, each with its own loss draw.
- **Receiving**: every radio on the sender's channel hears a broadcast; only the
  destination takes a unicast. What :meth:`SimRadio.receive` returns are :class:`AirFrame`
  — ``RadioFrame`` with the ``dst`` and ``rx_time_us`` that ``esp_now_recv_info_t`` also
  carries. A v1.0 radio drops a body above 250 bytes.

Timing, all in the simulation's µs (``clock``: an object with ``now_us()``, e.g.
``sim_bridge.world.clock.SimClock``, or a callable returning µs; default a new ``SimClock``):
a frame handed to ``send`` at t is ready after the stack latency, ``latency_s`` plus a
uniform draw in ±``jitter_s`` (the field's 5–7 ms for a lone broadcast, reference
``protocols.md`` §8). It then waits for its channel to be free (one frame on a channel at a
time: a busy channel serializes frames, in the order they were handed over), DIFS (50 µs)
and a random backoff of 0..CW slots (20 µs; CW 31, doubling per retry up to 1023), and
occupies the channel for ``protocol.espnow.airtime_us`` of its frame (1 Mbps, long
preamble). A unicast attempt is followed by SIFS + the 304 µs ACK (or the ACK timeout) on
the channel. Receivers get the packet when its last bit has arrived; the sender's callback
comes after the ACK (unicast) or the frame (broadcast). Positions, channels and loss are
drawn when the frame is handed to ``send``. Frames never collide (carrier sense is taken to
work); what is lost is what ``loss`` and the sensitivity say.

Signal: ``rssi = rssi_at_1m_dbm − 10·path_loss_exponent·log10(d / 1 m) + N(0, rssi_noise_db)``
(log-distance path loss; closer than 1 m counts as 1 m; radios without a ``position_fn`` are
1 m from everyone). A packet is lost if its RSSI falls below ``sensitivity_dbm``, and
independently with probability ``loss`` per receiver and attempt. At the defaults (−40 dBm
at 1 m, exponent 2.5, −95 dBm) the median range is ≈ 160 m.

Determinism: every draw comes from ``random.Random(seed)`` in the order the sends are made,
so the same seed and the same calls give the same outcomes and times.

Across processes: :class:`UdpAir` joins the ``Air`` of this process to those of others
over UDP on loopback (see its doc).
"""

from __future__ import annotations

import contextlib
import heapq
import ipaddress
import json
import math
import operator
import random
import socket
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from typing import Any

from firmware_ref.hal import RadioError, RadioFrame
from protocol import espnow
from protocol.espnow import (
    BROADCAST_MAC,
    ESP_NOW_ETH_ALEN,
    ESP_NOW_MAX_TOTAL_PEER_NUM,
    airtime_us,
    format_mac,
    frame_length,
    max_data_len,
)
from sim_bridge.links.sockets import _readable
from sim_bridge.world.clock import SimClock

__all__ = [
    "ACK_US",
    "CW_MAX",
    "CW_MIN",
    "DEFAULT_CHANNEL",
    "DEFAULT_JITTER_S",
    "DEFAULT_LATENCY_S",
    "DIFS_US",
    "PATH_LOSS_EXPONENT",
    "RSSI_AT_1M_DBM",
    "RSSI_NOISE_DB",
    "RX_QUEUE_LEN",
    "SENSITIVITY_DBM",
    "SIFS_US",
    "SLOT_US",
    "TX_PENDING_LIMIT",
    "UNICAST_ATTEMPTS",
    "Air",
    "AirFrame",
    "SimRadio",
    "UdpAir",
]

DEFAULT_LATENCY_S = 0.005  # protocols.md §8: 5–7 ms for a lone broadcast (with the air time)
DEFAULT_JITTER_S = 0.001
RSSI_AT_1M_DBM = -40.0
PATH_LOSS_EXPONENT = 2.5
RSSI_NOISE_DB = 2.0  # shadowing, σ per packet
SENSITIVITY_DBM = -95.0
UNICAST_ATTEMPTS = 3  # chosen: "a few" MAC attempts per unicast
DEFAULT_CHANNEL = 1
# 802.11b DSSS MAC timing
SLOT_US = 20
SIFS_US = 10
DIFS_US = SIFS_US + 2 * SLOT_US  # 50 µs
CW_MIN = 31
CW_MAX = 1023
ACK_US = airtime_us(14)  # a 14-byte ACK at 1 Mbps: 304 µs
TX_PENDING_LIMIT = 16  # chosen: sends awaiting their callback before NO_MEM
RX_QUEUE_LEN = 256  # chosen: received packets a radio holds until receive() is called


class AirFrame(RadioFrame):
    """A received packet: ``RadioFrame(src, data, rssi_dbm)`` with the destination MAC
    (``dst``: the receiver's or broadcast) and the receiver's clock at arrival
    (``rx_time_us``, µs, wraps at 2³²), as ``esp_now_recv_info_t`` gives them. Compares
    equal to the plain ``RadioFrame``."""

    @classmethod
    def make(cls, src: bytes, data: bytes, rssi_dbm: int, dst: bytes, rx_time_us: int) -> AirFrame:
        frame = cls(src, data, rssi_dbm)
        frame.dst = dst
        frame.rx_time_us = rx_time_us & 0xFFFFFFFF
        return frame


def _check_mac(field: str, mac: Any) -> bytes:
    if not isinstance(mac, (bytes, bytearray)) or len(mac) != ESP_NOW_ETH_ALEN:
        raise RadioError("ESP_ERR_ESPNOW_ARG", f"{field}: expected 6 bytes, got {mac!r}")
    return bytes(mac)


def _check_channel(channel: Any) -> int:
    if isinstance(channel, bool) or not isinstance(channel, int) or not 1 <= channel <= 14:
        raise ValueError(f"channel: must be 1..14, got {channel!r}")
    return channel


def _position(fn: Callable[[], Sequence[float]] | None) -> tuple[float, float, float] | None:
    if fn is None:
        return None
    x, y, z = fn()
    return (float(x), float(y), float(z))


class _Station:
    """Something on the air that can receive: a local SimRadio or a remote one."""

    mac: bytes
    channel: int
    espnow_version: int
    powered: bool

    def position(self) -> tuple[float, float, float] | None:
        raise NotImplementedError

    def _deliver(self, frame: AirFrame) -> None:
        raise NotImplementedError


class SimRadio(_Station):
    """One simulated ESP32's ESP-NOW, a ``firmware_ref.hal.Radio`` (see the module doc).

    Besides the HAL calls: ``channel``/``set_channel`` (``esp_wifi_set_channel``),
    ``espnow_version``, ``powered`` (False: hears nothing, ``send`` raises NOT_INIT),
    ``peers``, ``position()``, ``stats`` and ``close()`` (leave the air).
    """

    def __init__(
        self,
        air: Air,
        mac: bytes,
        position_fn: Callable[[], Sequence[float]] | None,
        channel: int,
        espnow_version: int,
    ) -> None:
        self.air = air
        self._mac = mac
        self.position_fn = position_fn
        self.channel = _check_channel(channel)
        if espnow_version not in (1, 2):
            raise ValueError(f"espnow_version: must be 1 or 2, got {espnow_version!r}")
        self.espnow_version = espnow_version
        self.powered = True
        self._peers: dict[bytes, int] = {}  # mac → channel (0: the current one)
        self._rx: deque[AirFrame] = deque()
        self._callbacks: list[tuple[bytes, bool]] = []
        self.pending = 0  # sends awaiting their callback
        self.stats = {
            "sent": 0,
            "send_ok": 0,
            "send_fail": 0,
            "received": 0,
            "rx_overflows": 0,
            "rx_too_long": 0,
        }

    # -- the HAL -----------------------------------------------------------------------------

    @property
    def mac(self) -> bytes:
        return self._mac

    def add_peer(self, mac: bytes, channel: int = 0) -> None:
        mac = _check_mac("mac", mac)
        if isinstance(channel, bool) or not isinstance(channel, int) or not 0 <= channel <= 14:
            raise RadioError("ESP_ERR_ESPNOW_ARG", f"channel: must be 0..14, got {channel!r}")
        if mac in self._peers:
            raise RadioError("ESP_ERR_ESPNOW_EXIST", format_mac(mac))
        if len(self._peers) >= ESP_NOW_MAX_TOTAL_PEER_NUM:
            raise RadioError("ESP_ERR_ESPNOW_FULL", f"{len(self._peers)} peers")
        self._peers[mac] = channel

    def del_peer(self, mac: bytes) -> None:
        mac = _check_mac("mac", mac)
        if self._peers.pop(mac, None) is None:
            raise RadioError("ESP_ERR_ESPNOW_NOT_FOUND", format_mac(mac))

    def send(self, mac: bytes, data: bytes) -> None:
        if not self.powered:
            raise RadioError("ESP_ERR_ESPNOW_NOT_INIT", "the radio is off")
        mac = _check_mac("mac", mac)
        if not isinstance(data, (bytes, bytearray)):
            raise RadioError("ESP_ERR_ESPNOW_ARG", f"data: expected bytes, got {type(data)}")
        limit = max_data_len(self.espnow_version)
        if len(data) > limit:
            raise RadioError("ESP_ERR_ESPNOW_ARG", f"{len(data)} bytes exceeds {limit}")
        if mac not in self._peers:
            raise RadioError("ESP_ERR_ESPNOW_NOT_FOUND", f"{format_mac(mac)} is not a peer")
        if self._peers[mac] not in (0, self.channel):
            raise RadioError(
                "ESP_ERR_ESPNOW_CHAN",
                f"peer on channel {self._peers[mac]}, interface on {self.channel}",
            )
        self.air.pump()  # the Wi-Fi task runs on its own: callbacks due by now are done
        if self.pending >= TX_PENDING_LIMIT:
            raise RadioError("ESP_ERR_ESPNOW_NO_MEM", f"{self.pending} sends pending")
        self.pending += 1
        self.stats["sent"] += 1
        self.air._transmit(self, mac, bytes(data))

    def receive(self) -> list[RadioFrame]:
        self.air.pump()
        if not self._rx:
            return []  # polled every tick: mostly nothing
        out = list(self._rx)
        self._rx.clear()
        return out

    def sent(self) -> list[tuple[bytes, bool]]:
        self.air.pump()
        if not self._callbacks:
            return []
        out, self._callbacks = self._callbacks, []
        return out

    # -- beyond the HAL ----------------------------------------------------------------------

    def set_channel(self, channel: int) -> None:
        """``esp_wifi_set_channel``: move to ``channel`` (1–14); ``ValueError`` otherwise."""
        self.channel = _check_channel(channel)

    @property
    def peers(self) -> list[bytes]:
        """The peer table's MACs, in the order added."""
        return list(self._peers)

    def position(self) -> tuple[float, float, float] | None:
        """Where the radio is (m), from ``position_fn``; None without one."""
        return _position(self.position_fn)

    def close(self) -> None:
        """Leave the air (the MAC can be used again)."""
        self.air._remove(self)

    def _deliver(self, frame: AirFrame) -> None:
        if not self.powered:
            return
        if len(frame.data) > max_data_len(self.espnow_version):
            self.stats["rx_too_long"] += 1
            return
        if len(self._rx) >= RX_QUEUE_LEN:
            self.stats["rx_overflows"] += 1
            return
        self.stats["received"] += 1
        self._rx.append(frame)

    def _callback(self, mac: bytes, ok: bool) -> None:
        self.pending -= 1
        self.stats["send_ok" if ok else "send_fail"] += 1
        self._callbacks.append((mac, ok))

    def __repr__(self) -> str:
        return f"SimRadio({format_mac(self._mac)}, channel {self.channel})"


class Air:
    """The shared medium of one process (see the module doc for the model).

    ``capture``, if given, is called as ``capture(t_us, channel, frame)`` for every
    transmission attempt, with the 802.11 ESP-NOW frame's bytes and FCS
    (``protocol.espnow.decode_frame(frame, fcs=True)`` reads them; retries have the Retry
    flag). ``stats`` counts frames, attempts, deliveries and losses.
    """

    def __init__(
        self,
        seed: int = 0,
        loss: float = 0.0,
        latency_s: float = DEFAULT_LATENCY_S,
        jitter_s: float = DEFAULT_JITTER_S,
        *,
        rssi_at_1m_dbm: float = RSSI_AT_1M_DBM,
        path_loss_exponent: float = PATH_LOSS_EXPONENT,
        rssi_noise_db: float = RSSI_NOISE_DB,
        sensitivity_dbm: float = SENSITIVITY_DBM,
        unicast_attempts: int = UNICAST_ATTEMPTS,
        rate_mbps: float = 1.0,
        clock: Any = None,
        capture: Callable[[int, int, bytes], None] | None = None,
    ) -> None:
        if isinstance(loss, bool) or not isinstance(loss, (int, float)) or not 0 <= loss <= 1:
            raise ValueError(f"loss: must be a probability 0..1, got {loss!r}")
        for name, value in (
            ("latency_s", latency_s),
            ("jitter_s", jitter_s),
            ("rssi_noise_db", rssi_noise_db),
        ):
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ValueError(f"{name}: must be a finite number >= 0, got {value!r}")
        if not isinstance(path_loss_exponent, (int, float)) or not path_loss_exponent > 0:
            raise ValueError(f"path_loss_exponent: must be > 0, got {path_loss_exponent!r}")
        if isinstance(unicast_attempts, bool) or not isinstance(unicast_attempts, int):
            raise ValueError(f"unicast_attempts: must be an int >= 1, got {unicast_attempts!r}")
        if unicast_attempts < 1:
            raise ValueError(f"unicast_attempts: must be an int >= 1, got {unicast_attempts!r}")
        airtime_us(0, rate_mbps)  # raises ValueError for a rate 802.11b does not have
        if clock is None:
            clock = SimClock()
        if hasattr(clock, "now_us"):
            self._now: Callable[[], int] = clock.now_us
        elif callable(clock):
            self._now = clock
        else:
            raise ValueError(f"clock: needs now_us() or to be callable, got {clock!r}")
        self.clock = clock
        self.seed = seed
        self.loss = float(loss)
        self.latency_s = float(latency_s)
        self.jitter_s = float(jitter_s)
        self.rssi_at_1m_dbm = float(rssi_at_1m_dbm)
        self.path_loss_exponent = float(path_loss_exponent)
        self.rssi_noise_db = float(rssi_noise_db)
        self.sensitivity_dbm = float(sensitivity_dbm)
        self.unicast_attempts = unicast_attempts
        self.rate_mbps = rate_mbps
        self.capture = capture
        self._rng = random.Random(seed)
        self._frame_rng = random.Random(f"{seed}/frame bytes")  # captures only: no effect
        self._stations: dict[bytes, _Station] = {}
        self._busy_until: dict[int, int] = {}
        self._events: list[tuple[int, int, Callable[[], None]]] = []
        self._event_seq = 0
        self._frame_seq: dict[bytes, int] = {}
        self.stats = {
            "frames": 0,  # sends handed to the air
            "attempts": 0,  # transmissions (unicast retries included)
            "delivered": 0,  # packets that reached a receiver
            "lost": 0,  # per receiver and attempt: the loss draw
            "below_sensitivity": 0,  # per receiver and attempt: too weak
        }

    # -- radios ------------------------------------------------------------------------------

    def now_us(self) -> int:
        """The simulation's time (µs)."""
        return int(self._now())

    def radio(
        self,
        mac: bytes | str,
        position_fn: Callable[[], Sequence[float]] | None = None,
        *,
        channel: int = DEFAULT_CHANNEL,
        espnow_version: int = 1,
    ) -> SimRadio:
        """A new radio on this air with station MAC ``mac`` (6 bytes or "aa:bb:..."),
        at ``position_fn()`` (x, y, z in m; any right-handed frame, e.g. NED) when given.
        ``ValueError`` for a malformed, multicast or already used MAC."""
        if isinstance(mac, str):
            mac = espnow.parse_mac(mac)
        if not isinstance(mac, (bytes, bytearray)) or len(mac) != ESP_NOW_ETH_ALEN:
            raise ValueError(f"mac: expected 6 bytes, got {mac!r}")
        mac = bytes(mac)
        if espnow.is_multicast(mac):
            raise ValueError(f"mac: {format_mac(mac)} is a group address, not a station")
        if mac in self._stations:
            raise ValueError(f"mac: {format_mac(mac)} is already on the air")
        radio = SimRadio(self, mac, position_fn, channel, espnow_version)
        self._stations[mac] = radio
        return radio

    @property
    def radios(self) -> list[SimRadio]:
        """The radios of this process on the air."""
        return [s for s in self._stations.values() if isinstance(s, SimRadio)]

    def _add_station(self, station: _Station) -> bool:
        if station.mac in self._stations:
            return False
        self._stations[station.mac] = station
        return True

    def _remove(self, station: _Station) -> None:
        if self._stations.get(station.mac) is station:
            del self._stations[station.mac]

    # -- the model ---------------------------------------------------------------------------

    def expected_rssi(self, distance_m: float) -> float:
        """The mean RSSI (dBm) at ``distance_m`` (log-distance path loss, no noise)."""
        d = max(1.0, float(distance_m))
        return self.rssi_at_1m_dbm - 10.0 * self.path_loss_exponent * math.log10(d)

    @staticmethod
    def distance(a: _Station, b: _Station) -> float:
        """Metres between two stations; 1 m if either has no position."""
        pa, pb = a.position(), b.position()
        if pa is None or pb is None:
            return 1.0
        return math.dist(pa, pb)

    def channel_busy_until(self, channel: int) -> int:
        """When the last frame handed to the air on ``channel`` leaves it (µs)."""
        return self._busy_until.get(channel, 0)

    def _draw(self, sender: _Station, receiver: _Station) -> tuple[bool, int]:
        rssi = self.expected_rssi(self.distance(sender, receiver))
        rssi += self._rng.gauss(0.0, self.rssi_noise_db) if self.rssi_noise_db else 0.0
        lost = self._rng.random() < self.loss
        rssi_dbm = max(-128, min(127, round(rssi)))
        if lost:
            self.stats["lost"] += 1
            return False, rssi_dbm
        if rssi < self.sensitivity_dbm:
            self.stats["below_sensitivity"] += 1
            return False, rssi_dbm
        return True, rssi_dbm

    def _transmit(self, sender: SimRadio, dest: bytes, data: bytes) -> None:
        now = self.now_us()
        rng = self._rng
        self.stats["frames"] += 1
        delay = self.latency_s + (
            rng.uniform(-self.jitter_s, self.jitter_s) if self.jitter_s else 0
        )
        ready = now + max(0, round(delay * 1e6))
        channel = sender.channel
        broadcast = dest == BROADCAST_MAC
        if broadcast:
            receivers = [
                s
                for s in self._stations.values()
                if s is not sender and s.powered and s.channel == channel
            ]
        else:
            target = self._stations.get(dest)
            ok = target is not None and target is not sender
            receivers = [target] if ok and target.powered and target.channel == channel else []
        air_us = airtime_us(frame_length(len(data), sender.espnow_version), self.rate_mbps)
        t = max(ready, self._busy_until.get(channel, 0))
        cw = CW_MIN
        success = broadcast
        seq = self._frame_seq.get(sender.mac, 0)
        self._frame_seq[sender.mac] = (seq + 1) & 0xFFF
        for attempt in range(1 if broadcast else self.unicast_attempts):
            t += DIFS_US + rng.randint(0, cw) * SLOT_US
            end = t + air_us
            self.stats["attempts"] += 1
            if self.capture is not None:
                self._capture(t, channel, sender, dest, data, seq, attempt)
            for receiver in receivers:
                arrived, rssi = self._draw(sender, receiver)
                if arrived:
                    self.stats["delivered"] += 1
                    frame = AirFrame.make(sender.mac, data, rssi, dest, end)
                    self._schedule(end, lambda r=receiver, f=frame: r._deliver(f))
                    success = True
            t = end
            if broadcast:
                break
            t += SIFS_US + ACK_US  # the ACK, or the wait for it
            if success:
                break
            cw = min(2 * cw + 1, CW_MAX)
        self._busy_until[channel] = t
        self._schedule(t, lambda: sender._callback(dest, success))

    def _capture(
        self, t: int, channel: int, sender: _Station, dest: bytes, data: bytes, seq: int, retry: int
    ) -> None:
        frame = espnow.encode_frame(
            dest,
            sender.mac,
            data,
            version=sender.espnow_version,
            random_value=self._frame_rng.randbytes(4),
            sequence_number=seq,
            duration=0 if dest == BROADCAST_MAC else SIFS_US + ACK_US,
            flags=0x08 if retry else 0,  # Retry
            fcs=True,
        )
        assert self.capture is not None
        self.capture(t, channel, frame)

    # -- events ------------------------------------------------------------------------------

    def _schedule(self, t_us: int, action: Callable[[], None]) -> None:
        self._event_seq += 1
        heapq.heappush(self._events, (t_us, self._event_seq, action))

    def pump(self) -> int:
        """Deliver what has arrived by now (packets, send callbacks); returns how many
        events ran. The radios' ``receive`` and ``sent`` call it; a runner may too."""
        events = self._events
        if not events:
            return 0
        now = self._now()  # now_us() without the call
        if type(now) is not int:
            now = int(now)
        n = 0
        while events and events[0][0] <= now:
            _, _, action = heapq.heappop(events)
            action()
            n += 1
        return n

    @property
    def next_event_us(self) -> int | None:
        """When the next packet or callback is due (µs), None if nothing is on the air."""
        return self._events[0][0] if self._events else None


# ---------------------------------------------------------------------------------------
# Across processes

_MAGIC = b"CQAIR1"
_HELLO = b"H"
_DELIVER = b"D"
_MAX_DATAGRAM = 65507
_RECV_PER_PUMP = 4096


def _loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _radio_info(raw: Any) -> dict:
    """A radio of a hello, checked and normalized; ValueError/TypeError/KeyError if bad."""
    mac = espnow.parse_mac(raw["mac"])
    if espnow.is_multicast(mac):
        raise ValueError(f"mac: {format_mac(mac)} is a group address")
    version = int(raw.get("espnow_version", 1))
    if version not in (1, 2):
        raise ValueError(f"espnow_version: {version!r}")
    pos = raw.get("position")
    if pos is not None:
        if len(pos) != 3:
            raise ValueError(f"position: {pos!r}")
        pos = (float(pos[0]), float(pos[1]), float(pos[2]))
        if not all(math.isfinite(v) for v in pos):
            raise ValueError(f"position: {pos!r}")
    return {
        "mac": mac,
        "channel": _check_channel(int(raw["channel"])),
        "espnow_version": version,
        "powered": bool(raw.get("powered", True)),
        "position": pos,
    }


class _RemoteStation(_Station):
    """A radio of another process, as its hellos describe it; delivering to it sends a
    datagram to its process."""

    def __init__(self, bridge: UdpAir, node: tuple[str, int], info: dict) -> None:
        self.bridge = bridge
        self.node = node
        self.mac = info["mac"]
        self.update(info)

    def update(self, info: dict) -> None:
        """Take a hello's (normalized) description of the radio."""
        self.channel = info["channel"]
        self.espnow_version = info["espnow_version"]
        self.powered = info["powered"]
        self._position = info["position"]

    def position(self) -> tuple[float, float, float] | None:
        return self._position

    def _deliver(self, frame: AirFrame) -> None:
        self.bridge._send_delivery(self, frame)


class UdpAir:
    """Joins this process's :class:`Air` to the ``Air`` of other processes over UDP on
    loopback, so their radios hear each other.

    Each bridge binds ``host:port`` (a loopback address; port 0 picks a free one, see
    ``port``) and sends to its **peers**: the ``peers`` given (``(host, port)`` pairs or
    ports on ``host``) and every bridge it has heard from or been told about. So one
    well-known port is enough: start one process with ``UdpAir(air, port=47000)`` and the
    others with ``UdpAir(air, peers=[47000])``; hellos carry the bridges each one has heard
    from, and the bridges find each other. Call :meth:`pump` often (each tick of the runner).

    Datagrams (``CQAIR1`` + kind):

    - ``H`` hello (every ``hello_interval_s`` of wall time, on a change, and in answer to a
      new bridge): JSON with this process's radios (MAC, channel, ESP-NOW version, power,
      position) and the peers it knows. The receiver puts these radios on its air as remote
      stations; a bridge not heard from for ``peer_timeout_s`` is forgotten.
    - ``D`` delivery: receiver MAC (6 B), RSSI (i8), then the 802.11 ESP-NOW frame with FCS
      (``protocol.espnow``). The **sending** process's air decides everything — latency,
      channel time, loss, RSSI, the unicast ACK — with the remote radio's last announced
      position, and sends a delivery only for a packet that arrived; the receiving process
      hands it to its radio at once (``rx_time_us`` = its clock then).

    Within a process the air stays deterministic for a seed; across processes the
    interleaving follows the wall clock and is not. A remote radio with the MAC of a local
    one is ignored (``stats["conflicts"]``). Not thread-safe: one caller owns each bridge.
    """

    def __init__(
        self,
        air: Air,
        port: int = 0,
        peers: Iterable[int | tuple[str, int]] = (),
        *,
        host: str = "127.0.0.1",
        hello_interval_s: float = 0.2,
        peer_timeout_s: float = 3.0,
        wall: Callable[[], float] = time.monotonic,
    ) -> None:
        if not _loopback(host):
            raise ValueError(f"host: {host!r} is not a loopback address (127.0.0.0/8, ::1)")
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise ValueError(f"port: must be 0..65535, got {port!r}")
        if not hello_interval_s > 0 or not peer_timeout_s > hello_interval_s:
            raise ValueError(
                f"hello_interval_s {hello_interval_s!r} must be > 0 and below "
                f"peer_timeout_s {peer_timeout_s!r}"
            )
        self._static: set[tuple[str, int]] = set()
        for peer in peers:
            address = (host, peer) if isinstance(peer, int) else (str(peer[0]), int(peer[1]))
            if not _loopback(address[0]) or not 1 <= address[1] <= 65535:
                raise ValueError(f"peers: {peer!r} is not a loopback address with a port")
            self._static.add(address)
        self.air = air
        self.hello_interval_s = hello_interval_s
        self.peer_timeout_s = peer_timeout_s
        self._wall = wall
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            sock.bind((host, port))
        except OSError as exc:
            sock.close()
            raise OSError(exc.errno, f"UdpAir: cannot bind {host}:{port}: {exc.strerror}") from exc
        self._sock = sock
        self._incoming = _readable(sock)
        self.host = host
        self.port: int = sock.getsockname()[1]
        self.address = (host, self.port)
        self._static.discard(self.address)
        self._heard: dict[tuple[str, int], float] = {}  # peer → wall time last heard
        self._told: dict[tuple[str, int], float] = {}  # named in others' hellos → when
        self._remote: dict[tuple[str, int], dict[bytes, _RemoteStation]] = {}
        self._last_hello = -math.inf
        self._last_shape: str | None = None
        self._shape_fields: list[Any] = []  # what _shape() last built its string from
        self._shape_text = ""
        self.closed = False
        self.stats = {
            "hellos_sent": 0,
            "hellos_received": 0,
            "deliveries_sent": 0,
            "deliveries_received": 0,
            "bad_datagrams": 0,
            "undeliverable": 0,  # deliveries for a MAC not on this air
            "send_errors": 0,
            "conflicts": 0,
        }

    # -- public ------------------------------------------------------------------------------

    @property
    def peers(self) -> list[tuple[str, int]]:
        """The bridges this one sends to."""
        return sorted(self._static | set(self._heard) | set(self._told))

    @property
    def remote_radios(self) -> list[bytes]:
        """MACs of the other processes' radios now on this air."""
        return [mac for stations in self._remote.values() for mac in stations]

    def pump(self) -> int:
        """Run the air's due events (deliveries to remote radios leave then), read the
        datagrams that arrived, forget silent bridges, say hello when due; returns the
        datagrams read."""
        if self.closed:
            raise ValueError("UdpAir: pump() on a closed bridge")
        self.air.pump()
        n = self._read()
        now = self._wall()
        for peer, last in list(self._heard.items()):
            if now - last > self.peer_timeout_s:
                self._forget(peer)
        for peer, last in list(self._told.items()):
            if now - last > self.peer_timeout_s:
                del self._told[peer]
        # a radio that comes, goes or changes channel or power is announced at once; a
        # moving one at the hello interval
        shape = self._shape()
        if shape != self._last_shape or now - self._last_hello >= self.hello_interval_s:
            self._hello_all(shape)
        return n

    def close(self) -> None:
        """Leave: the remote radios leave this air, the socket closes (idempotent)."""
        if self.closed:
            return
        self.closed = True
        for peer in list(self._remote):
            self._drop_stations(peer)
        self._sock.close()

    def __enter__(self) -> UdpAir:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- hellos ------------------------------------------------------------------------------

    def _shape(self) -> str:
        """``_announcement(positions=False)``, asked every pump: built again only when a
        radio's fields in it are not the very objects they were at the last build (the
        string is a function of them, and building it costs far more than comparing)."""
        fields: list[Any] = []
        for radio in self.air.radios:
            fields += (radio.mac, radio.channel, radio.espnow_version, radio.powered)
        old = self._shape_fields
        if len(fields) != len(old) or not all(map(operator.is_, fields, old)):
            self._shape_fields = fields
            self._shape_text = self._announcement(positions=False)
        return self._shape_text

    def _announcement(self, positions: bool = True) -> str:
        radios = []
        for radio in self.air.radios:
            pos = radio.position() if positions else None
            radios.append(
                {
                    "mac": format_mac(radio.mac),
                    "channel": radio.channel,
                    "espnow_version": radio.espnow_version,
                    "powered": radio.powered,
                    "position": None if pos is None else [round(v, 3) for v in pos],
                }
            )
        return json.dumps({"radios": radios}, sort_keys=True)

    def _hello_all(self, shape: str) -> None:
        self._last_hello = self._wall()
        self._last_shape = shape
        announce = self._announcement()
        for peer in self.peers:
            self._hello(peer, announce)

    def _hello(self, peer: tuple[str, int], announce: str) -> None:
        body = json.loads(announce)
        # only bridges heard from directly: hearsay would keep a departed bridge alive
        body["peers"] = [list(p) for p in sorted(self._heard) if p != peer]
        self._sendto(_MAGIC + _HELLO + json.dumps(body).encode(), peer)
        self.stats["hellos_sent"] += 1

    def _on_hello(self, sender: tuple[str, int], payload: bytes) -> None:
        try:
            body = json.loads(payload)
            infos = [_radio_info(r) for r in body["radios"]]
            radios = {info["mac"]: info for info in infos}
            told = [(str(h), int(p)) for h, p in body.get("peers", [])]
        except (ValueError, KeyError, TypeError, IndexError, AttributeError):
            self.stats["bad_datagrams"] += 1
            return
        self.stats["hellos_received"] += 1
        new = sender not in self._heard
        self._heard[sender] = self._wall()
        self._told.pop(sender, None)
        for address in told:
            known = address == self.address or address in self._heard
            if not known and _loopback(address[0]) and 1 <= address[1] <= 65535:
                self._told[address] = self._heard[sender]
        stations = self._remote.setdefault(sender, {})
        for mac in list(stations):
            if mac not in radios:
                self.air._remove(stations.pop(mac))
        for mac, info in radios.items():
            if mac in stations:
                stations[mac].update(info)
                continue
            station = _RemoteStation(self, sender, info)
            if self.air._add_station(station):
                stations[mac] = station
            else:
                self.stats["conflicts"] += 1
        if new:
            self._hello(sender, self._announcement())

    def _forget(self, peer: tuple[str, int]) -> None:
        self._heard.pop(peer, None)
        self._drop_stations(peer)

    def _drop_stations(self, peer: tuple[str, int]) -> None:
        for station in self._remote.pop(peer, {}).values():
            self.air._remove(station)

    # -- deliveries --------------------------------------------------------------------------

    def _send_delivery(self, station: _RemoteStation, frame: AirFrame) -> None:
        if self.closed:
            return
        wire = espnow.encode_frame(
            frame.dst, frame.src, frame.data, version=2 if len(frame.data) > 250 else 1, fcs=True
        )
        rssi = frame.rssi_dbm.to_bytes(1, "little", signed=True)
        self._sendto(_MAGIC + _DELIVER + station.mac + rssi + wire, station.node)
        self.stats["deliveries_sent"] += 1

    def _on_delivery(self, payload: bytes) -> None:
        if len(payload) < 7:
            self.stats["bad_datagrams"] += 1
            return
        to_mac, rssi = payload[:6], int.from_bytes(payload[6:7], "little", signed=True)
        try:
            frame = espnow.decode_frame(payload[7:], fcs=True)
        except espnow.EspNowFrameError:
            self.stats["bad_datagrams"] += 1
            return
        station = self.air._stations.get(to_mac)
        if not isinstance(station, SimRadio):
            self.stats["undeliverable"] += 1
            return
        self.stats["deliveries_received"] += 1
        now = self.air.now_us()
        station._deliver(AirFrame.make(frame.source, frame.body, rssi, frame.destination, now))

    # -- the socket --------------------------------------------------------------------------

    def _read(self) -> int:
        n = 0
        if not self._incoming():
            return n  # the first recvfrom would raise BlockingIOError (every pump, mostly)
        for _ in range(_RECV_PER_PUMP):
            try:
                datagram, sender = self._sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionError:  # ICMP port unreachable from an earlier datagram
                continue
            n += 1
            sender = (sender[0], sender[1])
            if not datagram.startswith(_MAGIC) or len(datagram) < len(_MAGIC) + 1:
                self.stats["bad_datagrams"] += 1
                continue
            kind = datagram[len(_MAGIC) : len(_MAGIC) + 1]
            payload = datagram[len(_MAGIC) + 1 :]
            if kind == _HELLO:
                self._on_hello(sender, payload)
            elif kind == _DELIVER:
                if sender in self._heard:
                    self._heard[sender] = self._wall()
                self._on_delivery(payload)
            else:
                self.stats["bad_datagrams"] += 1
        return n

    def _sendto(self, datagram: bytes, peer: tuple[str, int]) -> None:
        with contextlib.suppress(BlockingIOError, InterruptedError, ConnectionError):
            self._sock.sendto(datagram, peer)
            return
        self.stats["send_errors"] += 1

    def __repr__(self) -> str:
        return f"UdpAir({self.host}:{self.port}, {len(self.peers)} peers)"
