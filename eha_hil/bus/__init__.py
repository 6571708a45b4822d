"""The CAN bus: opened from configuration, between two processes, and seen from outside."""
