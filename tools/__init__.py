"""Command-line tools (installed as package ``otsm_tools``): bench, trace, vcan helpers."""
