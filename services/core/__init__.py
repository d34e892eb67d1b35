"""The pure shared core: numpy in, numpy out; no bus, no service imports (see README, Services)."""
