"""One fleet drone flown byte for byte by a scripted ground station on the simulated air:
the virtual chips, the virtual F411 (over MSP or MAVLink), the fleet radio, and timed fleet
commands signed as a ground station signs them. For checks that need the whole firmware in
one process without real time (the float tracer's flights, the tick benchmark)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from firmware_ref.firmware import Firmware
from protocol import fleet as fp
from protocol.espnow import BROADCAST_MAC
from protocol.fleet import Command, ReplayWindow, SequenceCounter, encode_packet, verify
from sim_bridge.fc.virtual_f411 import VirtualFc
from sim_bridge.links.air import Air
from sim_bridge.runs.fleet import DroneSim, FleetConfig, drone_mac
from sim_bridge.world.clock import SimClock
from sim_bridge.world.environment import World

__all__ = ["DEFAULT_SCRIPT", "GS_MAC", "KEY", "ScriptedFlight", "ScriptedGround", "fly"]

KEY = fp.generate_key(bytes(range(32)))
GS_MAC = bytes.fromhex("240ac4000001")
DRONE = 1
#: (t_s, command): arm once the sensors are up, climb, a GOTO, a mission, land
DEFAULT_SCRIPT: tuple[tuple[float, Command], ...] = (
    (6.0, Command.arm()),
    (6.5, Command.takeoff(1500)),
    (10.0, Command.goto(1000, 500, -1500, yaw_cdeg=4500, speed_mm_s=800)),
    (13.0, Command.mission_upload([(0, 0, -1500), (300, -200, -1200)], speed_mm_s=500)),
    (13.5, Command.mission_start()),
    (17.0, Command.land()),
)


class ScriptedGround:
    """A ground station on the air: signs commands to drone 1, reads its ACKs."""

    def __init__(self, air: Air) -> None:
        self.radio = air.radio(GS_MAC)
        self.radio.add_peer(BROADCAST_MAC)
        self.radio.add_peer(drone_mac(DRONE))
        self.seq = SequenceCounter(1_700_000_000)
        self.window = ReplayWindow(64)
        self.acks: dict[int, int] = {}  # command seq -> ACK result

    def send(self, payload) -> None:
        data = encode_packet(KEY, payload, src=fp.GROUND_STATION_ID, dst=DRONE,
                             seq=self.seq.next(), echo=self.window.highest(DRONE))  # fmt: skip
        self.radio.send(drone_mac(DRONE), data)

    def hear(self) -> None:
        for frame in self.radio.receive():
            v = verify(frame.data, KEY)
            fresh = v.ok and self.window.accept(v.packet.src, v.packet.seq) is None
            if fresh and v.packet.type == fp.ACK:
                self.acks[v.packet.payload.command_seq] = v.packet.payload.result


@dataclass
class ScriptedFlight:
    """What :func:`fly` flew: the drone, the ground, the highest altitude (m, up)."""

    drone: DroneSim
    ground: ScriptedGround
    top_m: float = 0.0
    script: Sequence[tuple[float, Command]] = field(default_factory=tuple)


def fly(
    seconds: float = 21.0,
    fc_protocol: str = "msp",
    nmea_only: bool = False,
    script: Sequence[tuple[float, Command]] = DEFAULT_SCRIPT,
    wrap_tick: Callable[[Callable[[int], object]], Callable[[int], object]] | None = None,
) -> ScriptedFlight:
    """Fly drone 1 for ``seconds`` with ``script``; ``wrap_tick`` replaces the firmware's
    tick with a wrapper of it (a tracer, a timer); ``nmea_only``: a receiver stuck at NMEA."""
    clock, world = SimClock(), World()
    air = Air(seed=1, clock=clock)
    d = DroneSim(DRONE, FleetConfig(drones=1, key=KEY, realtime=False), clock, air, world, [])
    if fc_protocol == "mavlink":
        d.fc_line = VirtualFc(d.params, clock, 1, protocol="mavlink")
        d.fc = d.fc_line.fc
        d.firmware = Firmware(d.params, hal=d.rig.hal(), fc=d.fc_line.uart,
                              fc_protocol="mavlink", radio=d.radio, nvs=d.nvs)  # fmt: skip
    elif fc_protocol != "msp":
        raise ValueError(f"fc_protocol {fc_protocol!r}: msp or mavlink")
    if nmea_only:
        d.rig.receiver.ignore_config = True
    if wrap_tick is not None:
        d.firmware.tick = wrap_tick(d.firmware.tick)  # type: ignore[method-assign]
    gs = ScriptedGround(air)
    pending = list(script)
    flight = ScriptedFlight(d, gs, 0.0, tuple(script))
    for _ in range(round(seconds * 1000)):
        now = clock.now_us()
        if pending and now >= pending[0][0] * 1e6:
            gs.send(pending.pop(0)[1])
        d.tick(now)
        gs.hear()
        flight.top_m = max(flight.top_m, -d.plant.position()[2])
        clock.advance(1000)
    return flight
