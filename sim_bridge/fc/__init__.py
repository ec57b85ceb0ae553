"""The flight controllers a run flies with, one module each, behind one interface
(``interface.FlightController``).

``inline`` (the attitude cascade inside the loop, as the thesis's Simulink model),
``virtual_f411`` (the GepRC F411 running Betaflight, spoken to over MSP or MAVLink on a
simulated UART or a pty), ``betaflight_sitl`` (Betaflight's SITL build over UDP and TCP),
``external`` (a board outside the process, ``msp:LINK`` / ``mavlink:LINK``); ``motor_order``
maps the thesis's motor numbers to Betaflight's. ``hil`` is the MAVLink HIL bridge: a
flight controller flying the plant with no ESP32 in the loop (``corequad-sim bridge hil``).
"""
