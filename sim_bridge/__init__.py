"""Simulated robots (MuJoCo James and iCub) behind emulated CAN cards and Zenoh cameras."""
