"""Hardware-abstraction layer: CAN motor-control cards, cameras, clock and liveliness.

Usable on its own by anyone with a CAN robot; imports neither `confsm` nor `sim_bridge`.
"""
