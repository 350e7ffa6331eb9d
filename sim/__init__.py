"""Replay of audited sorting decisions on a simulated arm (PyBullet)."""
