"""What every service shares: the bus flags and config, the node runtime, logging."""
