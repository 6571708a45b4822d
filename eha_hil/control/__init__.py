"""Control core: pure, bus-free and clock-free (observer, controllers, references, check)."""
