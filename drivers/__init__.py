"""Arm backends: the simulated FR3 (MuJoCo) and, later, the real arm over Zenoh."""
