"""No float in the firmware's tick: whole byte-level flights (virtual chips, the virtual F411
over MSP and over MAVLink, the NEO-M8 in UBX and in NMEA fallback, fleet radio commands from
a ground station on the simulated air) with every ``Firmware.tick`` run under
``sim_bridge.studies.floatcheck.FloatTrace``; and the tracer's own check that it sees floats
where they are."""

from __future__ import annotations

import pytest

from firmware_ref import fixed as fx
from firmware_ref.estimation import MadgwickAHRS
from firmware_ref.firmware import Firmware
from firmware_ref.params import Params
from protocol import fleet as fp
from protocol.espnow import BROADCAST_MAC
from protocol.fleet import Command, ReplayWindow, SequenceCounter, encode_packet, verify
from sim_bridge.fc.virtual_f411 import VirtualFc
from sim_bridge.links.air import Air
from sim_bridge.runs.fleet import DroneSim, FleetConfig, drone_mac
from sim_bridge.studies.floatcheck import FloatTrace
from sim_bridge.world.clock import SimClock
from sim_bridge.world.environment import World

KEY = fp.generate_key(bytes(range(32)))
GS_MAC = bytes.fromhex("240ac4000001")
DRONE = 1
# (t_s, command): arm once the sensors are up, climb, fly, a mission, land
SCRIPT = (
    (6.0, Command.arm()),
    (6.5, Command.takeoff(1500)),
    (10.0, Command.goto(1000, 500, -1500, yaw_cdeg=4500, speed_mm_s=800)),
    (13.0, Command.mission_upload([(0, 0, -1500), (300, -200, -1200)], speed_mm_s=500)),
    (13.5, Command.mission_start()),
    (17.0, Command.land()),
)
SECONDS = 21


class Ground:
    """A ground station on the air: signs commands, reads the ACKs."""

    def __init__(self, air: Air) -> None:
        self.radio = air.radio(GS_MAC)
        self.radio.add_peer(BROADCAST_MAC)
        self.radio.add_peer(drone_mac(DRONE))
        self.seq = SequenceCounter(1_700_000_000)
        self.window = ReplayWindow(64)
        self.acks: dict[int, int] = {}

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


def fly(fc_protocol: str, nmea_only: bool, trace: FloatTrace) -> tuple[DroneSim, Ground, float]:
    """One scripted flight with every firmware tick traced; (drone, ground, top altitude)."""
    clock, world = SimClock(), World()
    air = Air(seed=1, clock=clock)
    d = DroneSim(DRONE, FleetConfig(drones=1, key=KEY, realtime=False), clock, air, world, [])
    if fc_protocol == "mavlink":
        d.fc_line = VirtualFc(d.params, clock, 1, protocol="mavlink")
        d.fc = d.fc_line.fc
        d.firmware = Firmware(d.params, hal=d.rig.hal(), fc=d.fc_line.uart,
                              fc_protocol="mavlink", radio=d.radio, nvs=d.nvs)  # fmt: skip
    if nmea_only:
        d.rig.receiver.ignore_config = True  # a receiver stuck at NMEA: the driver falls back
    tick = d.firmware.tick
    d.firmware.tick = lambda now: trace.run(tick, now)  # type: ignore[method-assign]
    gs = Ground(air)
    script = list(SCRIPT)
    top = 0.0
    for _ in range(SECONDS * 1000):
        now = clock.now_us()
        if script and now >= script[0][0] * 1e6:
            gs.send(script.pop(0)[1])
        d.tick(now)
        gs.hear()
        top = max(top, -d.plant.position()[2])
        clock.advance(1000)
    return d, gs, top


@pytest.mark.parametrize(
    ("fc_protocol", "nmea_only"), [("msp", False), ("mavlink", False), ("msp", True)]
)
def test_a_whole_flight_makes_no_float_in_the_tick(fc_protocol, nmea_only):
    trace = FloatTrace()
    d, gs, top = fly(fc_protocol, nmea_only, trace)
    # the flight went through what the tick has to do
    assert list(gs.acks.values()) == [fp.ACCEPTED] * len(SCRIPT)
    assert top > 1.2 and -d.plant.position()[2] < 0.2  # up to 1.5 m, and landed
    fw = d.firmware
    gnss = fw.drivers.gnss
    assert gnss.home is not None and fw.drivers.baro.ground_pa_q8 is not None
    if nmea_only:
        assert gnss.stats["fallback"] == 1 and gnss.stats["nmea_fixes"] > 10
    else:
        assert gnss.stats["nav_pvt"] > 100
    if fc_protocol == "msp":
        assert fw.fc_link.rates is not None  # the stick curves were built from MSP_RC_TUNING
    else:
        assert fw.fc_link.stats["messages"] > 1000 and fw.fc_link.stats["bad_values"] == 0
    assert trace.findings == {}, "\n".join(trace.report())


def test_the_tracer_sees_floats_where_they_are():
    trace = FloatTrace()
    trace.run(fx.from_float, 1.5)  # a float argument, a float constant, math.floor
    report = "\n".join(trace.report())
    assert "firmware_ref/fixed.py" in report and "local x" in report
    assert "float constant 0.5" in report and "call math.floor" in report
    trace = FloatTrace()
    ahrs = MadgwickAHRS(Params(), 2000)  # float32 by design (appendix D.2)
    trace.run(ahrs.update, 0, 0, 0, 0, 0, -fx.ONE * 9)
    assert any("numpy" in what or "float32" in repr(v) for (_, what), (_, v) in
               trace.findings.items())  # fmt: skip
    allowed = FloatTrace(allow=["firmware_ref.fixed:from_float"])
    allowed.run(fx.from_float, 1.5)
    assert allowed.findings == {}
    quiet = FloatTrace()
    assert quiet.run(fx.mul, 3 * fx.ONE, fx.ONE // 2) == 98304 and quiet.findings == {}
