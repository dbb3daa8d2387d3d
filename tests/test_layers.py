"""The layers' import contracts, each checked in a fresh interpreter (this test process has long
imported everything the other tests use, so its ``sys.modules`` proves nothing)."""

from __future__ import annotations

from support.interp import modules_after


def test_the_controller_daemon_does_not_load_numpy():
    """numpy costs the daemon import time, a thread and memory locked by mlockall, and nothing
    it runs needs it: the laws' and the regime tracker's array forms import it on first use."""
    mods = modules_after("import otsm_rt.controller, otsm_rt.cli")
    assert {"otsm_rt.controller", "otsm_rt.cli", "otsm_rt.daemon", "otsm_rt.laws",
            "otsm_rt.regime", "can"} <= mods  # the imports really ran
    assert "numpy" not in mods


def test_otsm_rt_imports_nothing_above_it():
    """otsm_rt (the controller side) must not import plant_emulator or the tools."""
    mods = modules_after(
        "import pkgutil, importlib, otsm_rt\n"
        "for m in pkgutil.walk_packages(otsm_rt.__path__, 'otsm_rt.'):\n"
        "    importlib.import_module(m.name)")
    assert {"otsm_rt.cli", "otsm_rt.daemon", "otsm_rt.regime", "otsm_rt.rt"} <= mods
    assert not {m for m in mods if m.split(".")[0] in ("plant_emulator", "otsm_tools")}
