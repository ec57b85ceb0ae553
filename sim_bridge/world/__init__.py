"""The world the drone flies in, and nothing that measures it.

``plant`` (the rigid body, motors, battery, drag, ground), ``contact`` (the soft-impact
model and its parameter sets, ``contact_calibrated.json``), ``truth`` (what the sensors
measure: the plant in flight, or a scripted trajectory), ``environment`` (home, atmosphere,
the Earth's field, geodesy), ``scenarios`` (what a run flies: obstacles, commands, metrics)
and ``clock`` (the simulated time every device, link and log of a run reads).
"""
