"""Runs of the gateway: lock-step, real time on a bus, and the real-time demo with its drive."""
