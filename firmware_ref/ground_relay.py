"""The ground ESP32's firmware: a dumb pipe between the laptop's USB serial and ESP-NOW.

``docs/fleet-protocol.md`` §8 specifies the serial link and §8.4 this behaviour:

- **Boot** (the first :meth:`GroundRelay.update`): the Wi-Fi channel from NVS
  (``relay_channel``, one byte 1–14) or :data:`DEFAULT_CHANNEL`; the broadcast peer is
  added; ``0x00`` (flushes whatever partial frame the laptop holds) and a RELAY_STATUS with
  the BOOT flag go up the serial link. RELAY_STATUS then follows every second, on
  STATUS_REQUEST and after SET_CHANNEL.
- **RADIO_TX** → ``esp_now_send`` to its destination. A unicast destination not yet in
  the peer table is added (channel 0 = the current one, unencrypted); when the table is
  full (:data:`ESP_NOW_MAX_TOTAL_PEER_NUM` = 20 with the broadcast peer) the least recently
  used unicast peer is deleted first, so fleets of more than 19 drones work (receiving
  needs no peer entry). One send is in flight at a time: the next waits for the send
  callback, because ESP-IDF may reorder callbacks otherwise. Requests wait in a queue of
  ``tx_queue_len``; every RADIO_TX gets exactly one TX_STATUS, **in RADIO_TX order**, even a
  TX_QUEUE_FULL one: a request that finds the queue full is queued as its verdict only
  (handle and status, no data), answered when its turn comes. (Should even those pile up
  past ``verdict_backlog``, the TX_QUEUE_FULL goes out at once, and ``reordered`` counts it.)
  A send callback that does not come within ``send_timeout_us`` is reported TX_FAIL, and
  the late callback, if it ever comes, is discarded.
- **Every** ESP-NOW packet received → RADIO_RX with its source MAC and RSSI; the
  destination MAC and the receive time are taken from the frame when the radio gives them
  (attributes ``dst`` and ``rx_time_us``, as ``esp_now_recv_info_t`` has them; the HAL's
  :class:`~firmware_ref.hal.RadioFrame` does not), else this relay's MAC and the time of
  the update that polled it.
- **SET_CHANNEL** → the radio's ``set_channel`` (an optional method: the HAL's ``Radio``
  has none; without it the channel cannot change and a LOG error says so), the channel is
  stored in NVS, the peers are re-added for the new channel, then a RELAY_STATUS.

The relay holds no key and never interprets fleet packets. Malformed serial bytes never
raise: the parser counts them (``serial_errors`` in RELAY_STATUS, together with frames of
the relay → laptop direction, which the laptop has no business sending). No OS, clock or
randomness: time comes in as ``now_us``.
"""

from __future__ import annotations

import contextlib
from collections import OrderedDict, deque
from dataclasses import dataclass

from firmware_ref.hal import HalError, Nvs, Radio, RadioError, Uart
from protocol import espnow
from protocol import serial_link as sl
from protocol.espnow import BROADCAST_MAC, ESP_NOW_MAX_TOTAL_PEER_NUM, ESP_OK, format_mac
from protocol.stream import UNKNOWN_START

__all__ = [
    "DEFAULT_CHANNEL",
    "NVS_CHANNEL_KEY",
    "RELAY_FW_VERSION",
    "SEND_TIMEOUT_US",
    "STATUS_INTERVAL_US",
    "TX_QUEUE_LEN",
    "VERDICT_BACKLOG",
    "GroundRelay",
    "esp_err_code",
]

RELAY_FW_VERSION = (1, 0, 0)
DEFAULT_CHANNEL = 1  # where ESP-IDF's station sits when it has not joined an AP
NVS_CHANNEL_KEY = "relay_channel"  # NVS keys are at most 15 characters
STATUS_INTERVAL_US = 1_000_000  # §8.2: RELAY_STATUS every second
# 32 requests: a burst of one heartbeat per drone of a 25-drone fleet plus the broadcast
# fits; fleet packets are <= 250 B, so the queue costs ~8 kB of the ESP32's RAM
TX_QUEUE_LEN = 32
VERDICT_BACKLOG = 256  # TX_QUEUE_FULL answers waiting for their turn (3 bytes each in C)
# A send callback normally comes within a few ms (retries included); a missing one must
# not stall the queue for ever
SEND_TIMEOUT_US = 1_000_000
_SERIAL_READ_LIMIT = 16  # reads of up to 4096 bytes per update (bounded work per call)
_ESPNOW_VERSIONS = (1, 2)


def esp_err_code(name: str) -> int:
    """The ``esp_err_t`` value of an ``esp_now.h`` error name (``ESP_FAIL`` if unknown)."""
    value = getattr(espnow, name, None) if name.startswith("ESP_") else None
    return value if isinstance(value, int) else espnow.ESP_FAIL


@dataclass
class _Request:
    """A RADIO_TX waiting for its turn; ``verdict`` set: answered without sending."""

    handle: int
    dest: bytes
    data: bytes
    verdict: int | None = None


class GroundRelay:
    """The relay firmware on the ground ESP32.

    ``serial`` is the USB serial UART to the laptop, ``radio`` the ESP-NOW radio, ``nvs``
    (optional) where the channel survives a reboot. Call :meth:`update` from the main loop
    with the time in µs; it never raises on what arrives from the serial link or the air.
    """

    def __init__(
        self,
        serial: Uart,
        radio: Radio,
        nvs: Nvs | None = None,
        *,
        tx_queue_len: int = TX_QUEUE_LEN,
        verdict_backlog: int = VERDICT_BACKLOG,
        send_timeout_us: int = SEND_TIMEOUT_US,
    ) -> None:
        for name, value in (
            ("tx_queue_len", tx_queue_len),
            ("verdict_backlog", verdict_backlog),
            ("send_timeout_us", send_timeout_us),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: must be a positive int, got {value!r}")
        self.serial = serial
        self.radio = radio
        self.nvs = nvs
        self.tx_queue_len = tx_queue_len
        self.verdict_backlog = verdict_backlog
        self.send_timeout_us = send_timeout_us
        self.mac = bytes(radio.mac)
        self.channel = 0  # 0: Wi-Fi not started (before boot)
        self.booted = False
        self._boot_us = 0
        self._next_status_us = 0
        self._boot_flag = True
        self._parser = sl.SerialLinkParser()
        self._queue: deque[_Request] = deque()
        self._queued_sends = 0  # requests in the queue that carry data
        self._in_flight: _Request | None = None
        self._in_flight_since = 0
        self._orphans = 0  # timed-out sends whose late callbacks are still to be discarded
        self._broadcast_peer = False
        self._peers: OrderedDict[bytes, None] = OrderedDict()  # unicast, least recent first
        self.stats = {
            "rx_packets": 0,  # ESP-NOW packets received
            "tx_packets": 0,  # esp_now_send calls
            "tx_failures": 0,  # TX_STATUS other than TX_SUCCESS
            "rx_dropped": 0,  # received packets that cannot be forwarded (too long, bad MAC)
            "wrong_direction": 0,  # relay → laptop frames that came from the laptop
            "queue_full": 0,  # TX_QUEUE_FULL answers
            "reordered": 0,  # TX_QUEUE_FULL answered out of order (verdict backlog full)
            "peer_evictions": 0,  # LRU unicast peers deleted to make room
            "send_timeouts": 0,  # send callbacks that did not come in time
            "stray_callbacks": 0,  # send callbacks with no send in flight
            "status_sent": 0,  # RELAY_STATUS frames
        }

    # -- what the status reports ------------------------------------------------------------

    @property
    def peer_count(self) -> int:
        """Entries in the ESP-NOW peer table, broadcast included."""
        return len(self._peers) + (1 if self._broadcast_peer else 0)

    @property
    def peers(self) -> list[bytes]:
        """The unicast peers, least recently used first."""
        return list(self._peers)

    @property
    def queue_depth(self) -> int:
        """RADIO_TX requests waiting (the one in flight not counted)."""
        return len(self._queue)

    @property
    def in_flight(self) -> bool:
        """Whether an ``esp_now_send`` awaits its callback."""
        return self._in_flight is not None

    @property
    def serial_errors(self) -> int:
        """Frames the serial parser dropped (idle delimiters are not errors) and frames of
        the wrong direction."""
        dropped = self._parser.stats.dropped
        return (
            sum(n for reason, n in dropped.items() if reason != UNKNOWN_START)
            + self.stats["wrong_direction"]
        )

    def status(self, now_us: int) -> sl.RelayStatus:
        """The RELAY_STATUS this relay would send at ``now_us`` (BOOT flag until the first
        one has gone out)."""
        version = getattr(self.radio, "espnow_version", 1)
        return sl.RelayStatus(
            link_version=sl.SERIAL_LINK_VERSION,
            fw_major=RELAY_FW_VERSION[0],
            fw_minor=RELAY_FW_VERSION[1],
            fw_patch=RELAY_FW_VERSION[2],
            mac=self.mac,
            channel=self.channel,
            espnow_version=version if version in _ESPNOW_VERSIONS else 1,
            peer_count=min(self.peer_count, ESP_NOW_MAX_TOTAL_PEER_NUM),
            flags=sl.RELAY_STATUS_BOOT if self._boot_flag else 0,
            uptime_ms=((now_us - self._boot_us) // 1000) & 0xFFFFFFFF,
            rx_packets=self.stats["rx_packets"] & 0xFFFFFFFF,
            tx_packets=self.stats["tx_packets"] & 0xFFFFFFFF,
            tx_failures=self.stats["tx_failures"] & 0xFFFFFFFF,
            serial_errors=self.serial_errors & 0xFFFFFFFF,
        )

    # -- the main loop ----------------------------------------------------------------------

    def update(self, now_us: int) -> None:
        """One pass of the relay's loop at ``now_us``: boot (the first time), send
        callbacks → TX_STATUS, received packets → RADIO_RX, serial frames in, the next
        send, the periodic RELAY_STATUS."""
        if not self.booted:
            self._boot(now_us)
        self._collect_callbacks(now_us)
        self._forward_received(now_us)
        self._read_serial(now_us)
        self._check_timeout(now_us)
        self._start_sends(now_us)
        if now_us >= self._next_status_us:
            self._send_status(now_us)

    def _boot(self, now_us: int) -> None:
        self.booted = True
        self._boot_us = now_us
        channel = DEFAULT_CHANNEL
        stored = self._nvs_get(NVS_CHANNEL_KEY)
        if stored is not None:
            if len(stored) == 1 and 1 <= stored[0] <= 14:
                channel = stored[0]
            else:
                self._log(sl.LOG_WARNING, f"stored channel {stored.hex()} invalid, using {channel}")
        self.channel = self._apply_channel(channel, at_boot=True)
        self._ensure_broadcast_peer()
        self.serial.write(b"\x00")
        self._send_status(now_us)
        self._log(
            sl.LOG_INFO,
            f"ground relay {'.'.join(map(str, RELAY_FW_VERSION))} {format_mac(self.mac)} "
            f"channel {self.channel}",
        )

    # -- radio → laptop ---------------------------------------------------------------------

    def _collect_callbacks(self, now_us: int) -> None:
        for _mac, ok in self._radio_call(self.radio.sent, []):
            if self._orphans:
                self._orphans -= 1
                continue
            request = self._in_flight
            if request is None:
                self.stats["stray_callbacks"] += 1
                continue
            self._in_flight = None
            self._answer(request.handle, sl.TX_SUCCESS if ok else sl.TX_FAIL, ESP_OK)

    def _forward_received(self, now_us: int) -> None:
        for frame in self._radio_call(self.radio.receive, []):
            self.stats["rx_packets"] += 1
            try:
                src = bytes(frame.src)
                data = bytes(frame.data)
                rssi = max(-128, min(127, int(frame.rssi_dbm)))
                dst = getattr(frame, "dst", None)
                dst = self.mac if dst is None else bytes(dst)
                rx_time = getattr(frame, "rx_time_us", None)
                rx_time = int(now_us if rx_time is None else rx_time) & 0xFFFFFFFF
                out = sl.RadioRx(
                    src_mac=src, dst_mac=dst, rssi_dbm=rssi, rx_time_us=rx_time, data=data
                )
            except (TypeError, ValueError, AttributeError):
                self.stats["rx_dropped"] += 1
                continue
            self.serial.write(out.to_bytes())

    # -- laptop → relay ---------------------------------------------------------------------

    def _read_serial(self, now_us: int) -> None:
        for _ in range(_SERIAL_READ_LIMIT):
            chunk = self.serial.read(4096)
            if not chunk:
                break
            for frame in self._parser.feed(chunk):
                self._on_frame(now_us, frame)

    def _on_frame(self, now_us: int, frame: object) -> None:
        if isinstance(frame, sl.RadioTx):
            self._enqueue(frame)
        elif isinstance(frame, sl.StatusRequest):
            self._send_status(now_us)
        elif isinstance(frame, sl.SetChannel):
            self._set_channel(now_us, frame.channel)
        else:
            self.stats["wrong_direction"] += 1

    def _enqueue(self, frame: sl.RadioTx) -> None:
        if self._queued_sends < self.tx_queue_len:
            self._queue.append(_Request(frame.handle, frame.dest_mac, frame.data))
            self._queued_sends += 1
            return
        self.stats["queue_full"] += 1
        if len(self._queue) - self._queued_sends < self.verdict_backlog:
            self._queue.append(_Request(frame.handle, frame.dest_mac, b"", sl.TX_QUEUE_FULL))
        else:
            self.stats["reordered"] += 1
            self._answer(frame.handle, sl.TX_QUEUE_FULL, ESP_OK)

    def _set_channel(self, now_us: int, channel: int) -> None:
        self.channel = self._apply_channel(channel, at_boot=False)
        if self.channel == channel and self._nvs_get(NVS_CHANNEL_KEY) != bytes((channel,)):
            self._nvs_set(NVS_CHANNEL_KEY, bytes((channel,)))
        # peers were added with channel 0 (the current one): re-add them on the new channel
        macs = ([BROADCAST_MAC] if self._broadcast_peer else []) + list(self._peers)
        for mac in macs:
            with contextlib.suppress(RadioError):
                self.radio.del_peer(mac)
            try:
                self.radio.add_peer(mac, 0)
            except RadioError as exc:
                if exc.code != "ESP_ERR_ESPNOW_EXIST":
                    self._forget_peer(mac)
                    self._log(sl.LOG_WARNING, f"re-adding peer {format_mac(mac)}: {exc.code}")
        self._send_status(now_us)

    def _apply_channel(self, channel: int, *, at_boot: bool) -> int:
        setter = getattr(self.radio, "set_channel", None)
        if setter is None:
            if not at_boot:
                self._log(sl.LOG_ERROR, f"this radio cannot change channel (to {channel})")
            return getattr(self.radio, "channel", None) or self.channel or channel
        try:
            setter(channel)
        except (HalError, ValueError) as exc:
            self._log(sl.LOG_ERROR, f"cannot set channel {channel}: {exc}")
            return getattr(self.radio, "channel", None) or self.channel or DEFAULT_CHANNEL
        return channel

    # -- sending ----------------------------------------------------------------------------

    def _check_timeout(self, now_us: int) -> None:
        request = self._in_flight
        if request is not None and now_us - self._in_flight_since >= self.send_timeout_us:
            self._in_flight = None
            self._orphans += 1
            self.stats["send_timeouts"] += 1
            self._log(sl.LOG_WARNING, f"no send callback for {format_mac(request.dest)}")
            self._answer(request.handle, sl.TX_FAIL, ESP_OK)

    def _start_sends(self, now_us: int) -> None:
        while self._in_flight is None and self._queue:
            request = self._queue.popleft()
            if request.verdict is not None:
                self._answer(request.handle, request.verdict, ESP_OK)
                continue
            self._queued_sends -= 1
            error = self._ensure_peer(request.dest)
            if error is not None:
                self._answer(request.handle, sl.TX_PEER_ERROR, esp_err_code(error))
                continue
            self.stats["tx_packets"] += 1
            try:
                self.radio.send(request.dest, request.data)
            except RadioError as exc:
                self._answer(request.handle, sl.TX_SEND_ERROR, esp_err_code(exc.code))
                continue
            self._in_flight = request
            self._in_flight_since = now_us

    def _ensure_broadcast_peer(self) -> str | None:
        if self._broadcast_peer:
            return None
        try:
            self.radio.add_peer(BROADCAST_MAC, 0)
        except RadioError as exc:
            if exc.code != "ESP_ERR_ESPNOW_EXIST":
                self._log(sl.LOG_ERROR, f"adding the broadcast peer: {exc.code}")
                return exc.code
        self._broadcast_peer = True
        return None

    def _ensure_peer(self, mac: bytes) -> str | None:
        """Make ``mac`` a peer (evicting the least recently used unicast peer if the table
        is full); the error code if that fails."""
        if mac == BROADCAST_MAC:
            return self._ensure_broadcast_peer()
        if mac in self._peers:
            self._peers.move_to_end(mac)
            return None
        while self._peers and len(self._peers) >= ESP_NOW_MAX_TOTAL_PEER_NUM - 1:
            self._evict()
        try:
            self.radio.add_peer(mac, 0)
        except RadioError as exc:
            if exc.code == "ESP_ERR_ESPNOW_FULL" and self._peers:
                # the radio holds peers this relay did not add: make room once more
                self._evict()
                try:
                    self.radio.add_peer(mac, 0)
                except RadioError as again:
                    if again.code != "ESP_ERR_ESPNOW_EXIST":
                        return again.code
            elif exc.code != "ESP_ERR_ESPNOW_EXIST":
                return exc.code
        self._peers[mac] = None
        return None

    def _evict(self) -> None:
        mac, _ = self._peers.popitem(last=False)
        self.stats["peer_evictions"] += 1
        with contextlib.suppress(RadioError):  # already gone: the table has room either way
            self.radio.del_peer(mac)

    def _forget_peer(self, mac: bytes) -> None:
        if mac == BROADCAST_MAC:
            self._broadcast_peer = False
        else:
            self._peers.pop(mac, None)

    # -- output -----------------------------------------------------------------------------

    def _answer(self, handle: int, status: int, esp_err: int) -> None:
        if status != sl.TX_SUCCESS:
            self.stats["tx_failures"] += 1
        self.serial.write(sl.TxStatus(handle=handle, status=status, esp_err=esp_err).to_bytes())

    def _send_status(self, now_us: int) -> None:
        self.serial.write(self.status(now_us).to_bytes())
        self._boot_flag = False
        self.stats["status_sent"] += 1
        self._next_status_us = now_us + STATUS_INTERVAL_US

    def _log(self, level: int, text: str) -> None:
        raw = text.encode("utf-8")[: sl.MAX_LOG_TEXT]
        self.serial.write(sl.Log(level=level, text=raw.decode("utf-8", "ignore")).to_bytes())

    # -- HAL calls that must not take the relay down ----------------------------------------

    def _radio_call(self, fn, default):
        try:
            return fn()
        except HalError:
            return default

    def _nvs_get(self, key: str) -> bytes | None:
        if self.nvs is None:
            return None
        try:
            return self.nvs.get(key)
        except HalError:
            return None

    def _nvs_set(self, key: str, value: bytes) -> None:
        if self.nvs is None:
            return
        try:
            self.nvs.set(key, value)
        except HalError:
            self._log(sl.LOG_WARNING, f"cannot store {key}")
