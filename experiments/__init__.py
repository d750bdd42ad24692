"""Evaluation and what is built on it: map suites, the report, sweeps of the fleet, Ray."""
