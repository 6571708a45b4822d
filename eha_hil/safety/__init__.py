"""What stops the motor: the supervisor, its model checks, the pressure witness, states and
fault codes."""
