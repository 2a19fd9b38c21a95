"""Timing models in integer nanoseconds (pure, deterministic): CAN wire timing in `hil.timing.canbus`."""
