"""``otsm-tune``: identify the plant from a recorded run and recommend alpha.

:mod:`.identify` estimates m and the perturbation from arrays (no I/O), :mod:`.recommend`
turns that into alpha with the perturbed sliding condition and the simulator, :mod:`.cli` reads
the trace and writes the report and the config.
"""
