"""The runtime: CLI, fixed-rate loop, telemetry and recording."""
