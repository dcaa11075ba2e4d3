"""Benchmarks that compare minihumanoid with the libraries users run today."""
