"""The C twin of the flight logic as the simulator uses it: ``ctwin`` builds
``firmware_ref/c`` with cffi, fills its config structs from the Python objects and replays
the golden vectors; ``cfirmware`` is a ``Firmware`` whose tick runs in C (the SIL's
``--firmware c``). Below ``runs`` and ``studies``, which both use it.
"""
