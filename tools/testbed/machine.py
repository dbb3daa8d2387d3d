"""What kind of machine this process runs on: a user-mode-Linux guest, or not.

Why: the bench labels its figures with the machine and relaxes its watchdog timeouts inside the
UML guest (one slow CPU that stalls for tens of ms). That must not depend on who booted the
guest -- ``otsm-bench`` itself, ``tools/uml_run.py -- otsm-bench --bus socketcan`` typed by a
user, or CI -- so the guest is recognised from the kernel itself: a UML kernel reports itself in
``/proc/cpuinfo`` (``vendor_id : User Mode Linux``, ``model name : UML``); ``uname -r`` does
not (it is a plain release number), and the runner's ``OTSM_UML_GUEST=1`` is only a fallback
for a guest without /proc.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

UML_GUEST = "UML guest"
_CPUINFO_MARKS = (("vendor_id", "User Mode Linux"), ("model name", "UML"))


def uml_guest_evidence(cpuinfo: str | None = None, env: Mapping[str, str] | None = None
                       ) -> str | None:
    """Why this looks like a UML guest (``/proc/cpuinfo: model name : UML``), or None.

    *cpuinfo* and *env* default to this process's ``/proc/cpuinfo`` and environment (tests
    pass their own).
    """
    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
                cpuinfo = fh.read()
        except OSError:
            cpuinfo = ""
    for line in cpuinfo.splitlines():
        key, sep, value = line.partition(":")
        if not sep:
            continue
        for mark_key, mark_value in _CPUINFO_MARKS:
            if key.strip() == mark_key and value.strip() == mark_value:
                return f"/proc/cpuinfo: {mark_key} : {mark_value}"
    environ = os.environ if env is None else env
    if environ.get("OTSM_UML_GUEST") == "1":
        return "OTSM_UML_GUEST=1 (set by tools/uml_run.py)"
    return None


def in_uml_guest(cpuinfo: str | None = None, env: Mapping[str, str] | None = None) -> bool:
    """True inside a user-mode-Linux guest, whoever started it."""
    return uml_guest_evidence(cpuinfo, env) is not None


__all__ = ["UML_GUEST", "in_uml_guest", "uml_guest_evidence"]
