"""Studies made of many runs, or of their results: ``sweep`` (the wall scenario over approach
speeds, in parallel), ``fit`` (the contact parameters identified from a measured CoR),
``vectors`` (golden vectors of the fixed-point flight logic for its C twin), ``plots``.
"""
