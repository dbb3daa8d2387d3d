"""``otsm-ctl``: run an axis from the shell (status, enable/disable/clear/stop, move, watch)."""
