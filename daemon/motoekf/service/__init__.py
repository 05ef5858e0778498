"""Service room: the live ``motoekf run`` service on python-can, sd_notify, logging."""
