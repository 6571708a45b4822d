"""The gateway as a systemd service: sd_notify, readiness and watchdog, and the pre-flight check."""
