"""The simulator: CF2X constants and Table I (params.py), the controller (control.py), the MJX model (quadrotor.py)."""
