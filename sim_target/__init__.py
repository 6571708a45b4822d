"""The simulated EHA drive: plant, encoder, and (with the bus) the drive node."""
