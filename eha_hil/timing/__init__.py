"""Time of the loop: clocks, the fixed-rate scheduler, real-time requests, CPU latency."""
