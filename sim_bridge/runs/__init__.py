"""The jobs that fly: the world, the devices, the links, the logs and a flight controller put
together around the firmware.

``sil`` (the software-in-the-loop runner, ``corequad-sim sil``) with ``metrics`` (what each
scenario is judged by), ``fleet`` (N drones and the ground relay on the simulated air),
``hil`` (the MAVLink HIL bridge job), ``record`` (the drivers against the chips over a
scripted truth, to a cqlog), ``sitl`` (a stock Betaflight SITL binary provisioned and run in
a private network namespace), ``faults`` (what ``--fault`` injects), ``pacing`` (ticks
against the wall clock).
"""
