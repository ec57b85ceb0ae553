"""A flight controller outside the simulation, reached through a link spec: ``--fc msp:LINK``
or ``--fc mavlink:LINK`` (a real F411 on ``/dev/ttyACM0``, SITL's MSP port, an ArduPilot or
INAV board). A bench run: the firmware identifies, arms and steers the real board in real
time, and the plant's motors follow the outputs the board reports.
"""

from __future__ import annotations

from typing import Any

from firmware_ref.params import Params
from sim_bridge.fc.motor_order import betaflight_to_thesis
from sim_bridge.links import open_link

__all__ = ["ExternalFc"]


class ExternalFc:
    """``--fc msp:URL`` / ``mavlink:URL``: a flight controller outside the simulation (a real
    F411 on a serial port, SITL's MSP port, INAV/ArduPilot), reached through a link spec
    (``sim_bridge.links``). It measures its own IMU, which the plant cannot move, so this is a
    bench run: the firmware identifies it, arms it and sends it the sticks in real time, and
    the plant's motors follow what the FC reports it drives (MSP_MOTOR polled with
    ``fc.poll_motors``; MAVLink SERVO_OUTPUT_RAW), in Betaflight's QUADX order for MSP."""

    measures_imu = True
    realtime = True
    paces = False

    def __init__(self, params: Params, spec: str) -> None:
        protocol, _, url = spec.partition(":")
        if not url:
            raise ValueError(f"--fc {spec!r}: give the FC's link, e.g. msp:/dev/ttyACM0 or "
                             "msp:socket://127.0.0.1:5761")  # fmt: skip
        self.protocol = protocol
        if protocol == "msp":
            params.update({"fc.poll_motors": True})
        self.uart = open_link(url, baud=params["fc.baud"])

    def pwm(self, now_us, cmd, fw, rates, f_body, plant):
        us = fw.fc_link.motor_us
        if len(us) < 4:
            return (0.0, 0.0, 0.0, 0.0)
        if self.protocol == "msp":
            us = betaflight_to_thesis(us[:4])
        return tuple(min(max((u - 1000) / 1000.0, 0.0), 1.0) for u in us[:4])

    def metrics(self) -> dict[str, Any]:
        return {}

    def close(self) -> None:
        self.uart.close()
