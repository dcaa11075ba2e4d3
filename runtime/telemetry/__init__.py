"""Telemetry: one typed struct per topic (the single definition), its JSON Schema, and
the MCAP recorder. The daemon will publish the same structs over Zenoh."""
