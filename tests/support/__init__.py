"""Test-support modules (plain imports for the tests; fixtures and hooks stay in conftest.py)."""
