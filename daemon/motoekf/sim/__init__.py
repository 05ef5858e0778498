"""Simulation room: simulated rides (tracks, CAN logs, truth) and ``motoekf demo``."""
