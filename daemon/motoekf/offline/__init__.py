"""Offline room: ``motoekf replay`` of recorded logs, accuracy against a truth, ``motoekf tune``."""
