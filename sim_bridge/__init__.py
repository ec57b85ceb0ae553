"""The simulated world that exercises the firmware byte for byte: ``corequad-sim``.

Subpackages, each with one job (``docs/architecture.md`` draws them)::

    cli       corequad-sim: argument parsing; each verb calls one job of the packages below
    studies   sweeps, the contact fit, golden vectors, plots: many runs, or results of runs
    runs      the SIL runner, the fleet SIL, the HIL and record jobs, faults, pacing
    fc        the flight controllers a run flies with: virtual F411, inline cascade,
              Betaflight SITL, a board outside, the MAVLink HIL bridge
    links     where a UART goes (pyserial URLs, pty, udp, tcp, in-memory), the simulated air
    logs      cqlog: format, recording and replay HAL, passive decoding, reruns, digests
    devices   the virtual chips (MS5611, IST8310, NEO-M8, MPU6000), their bus and UART
              wires, the sensor rig, the value-level sensor models
    world     plant, contact, truth, environment, scenarios, the simulated clock

Imports point down this list and never up: a package imports only those named for it in
:data:`DEPENDS_ON` (and ``firmware_ref`` and ``protocol``, which sit below all of
``sim_bridge``); ``tests/test_layout.py`` reads every import of the repository and fails on
an import this table does not allow or on a cycle between modules. ``world`` knows nothing
of how it is measured, ``devices`` measure it, ``links`` carry the devices' bytes, ``logs``
keep bytes, ``fc`` are what the firmware commands, ``runs`` put them together.
"""

#: The subpackages each subpackage of ``sim_bridge`` may import (besides itself).
DEPENDS_ON: dict[str, frozenset[str]] = {
    "world": frozenset(),
    "devices": frozenset({"world"}),
    "links": frozenset({"devices", "world"}),
    "logs": frozenset({"world"}),
    "fc": frozenset({"devices", "links", "world"}),
    # the C twin (build, configs, the C firmware) needs only firmware_ref: the SIL's
    # --firmware c (runs) and the vector studies both use it
    "twin": frozenset(),
    "runs": frozenset({"fc", "devices", "links", "logs", "world", "twin"}),
    "studies": frozenset({"runs", "fc", "devices", "links", "logs", "world", "twin"}),
    "cli": frozenset({"studies", "runs", "fc", "devices", "links", "logs", "world", "twin"}),
}
