"""The iCub motor-control CAN layer: protocol, emulated cards, host driver, transports."""
