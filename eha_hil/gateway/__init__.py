"""The gateway: its configuration and its control cycle over the bus."""
