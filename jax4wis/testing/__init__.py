"""Test and benchmark helpers: independent reference implementations of the plant."""
