"""otsm-rt: optimal terminal sliding mode (OTSM) motion control over CAN.

The control law lives in :mod:`otsm_rt.laws` (pure functions), the wire format in
:mod:`otsm_rt.codec`, the real-time loop in :mod:`otsm_rt.controller`.
"""

__version__ = "0.1.0"
