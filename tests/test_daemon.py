"""The daemon skeleton (otsm_rt.daemon) on its own and under both daemons: the order of the
steps, the real-time and gc policy, exit codes, and the cleanup when the loop raises."""

from __future__ import annotations

import argparse
import signal
import uuid
from importlib.metadata import entry_points
from types import SimpleNamespace

import can
import pytest

from otsm_rt import cli as controller_cli
from otsm_rt import daemon, rt
from otsm_rt.config import ConfigError, RealtimeConfig
from otsm_rt.paths import config_dir
from plant_emulator import cli as plant_cli

DAEMONS = {
    "controller": (controller_cli.main, config_dir() / "controller.yaml"),
    "plant": (plant_cli.main, config_dir() / "plant.yaml"),
}


def chan() -> str:
    return f"otsm-daemon-{uuid.uuid4().hex[:8]}"


@pytest.fixture
def guard_modes(monkeypatch) -> list[str]:
    """The mode of every gc guard the daemons enter (the real guard still runs)."""
    modes: list[str] = []

    class Recording(rt.GcGuard):
        def __enter__(self) -> rt.GcGuard:
            modes.append(self.mode)
            return super().__enter__()

    monkeypatch.setattr(rt, "GcGuard", Recording)
    return modes


@pytest.fixture
def setups(monkeypatch) -> list[RealtimeConfig]:
    """Replace the real-time setup (SCHED_FIFO, mlockall) by a recorder that grants nothing."""
    calls: list[RealtimeConfig] = []

    def fake(cfg, log=None, system=None):
        calls.append(cfg)
        return rt.RealtimeReport(enabled=cfg.enabled, sched="SCHED_OTHER")

    monkeypatch.setattr(rt, "setup_realtime", fake)
    return calls


def run_daemon(name: str, *extra: str) -> int:
    main, config = DAEMONS[name]
    return main(["--config", str(config), "--interface", "virtual", "--channel", chan(),
                 "--duration", "0.05", *extra])


# ------------------------------------------------------------------ both daemons
@pytest.mark.parametrize("name", DAEMONS)
def test_realtime_disabled_leaves_gc_alone(name, guard_modes, setups):
    assert run_daemon(name, "--set", "realtime.enabled=false", "--set", "realtime.gc=disable") == 0
    assert [c.enabled for c in setups] == [False]  # asked, and it changes nothing
    assert guard_modes == ["off"]


@pytest.mark.parametrize("name", DAEMONS)
def test_realtime_enabled_applies_the_configured_gc_mode(name, guard_modes, setups):
    assert run_daemon(name, "--set", "realtime.gc=disable") == 0
    assert [(c.enabled, c.gc) for c in setups] == [(True, "disable")]
    assert guard_modes == ["disable"]


@pytest.mark.parametrize("name", DAEMONS)
def test_no_rt_skips_the_setup_and_the_gc_policy(name, guard_modes, setups, capsys):
    assert run_daemon(name, "--no-rt") == 0
    assert setups == [] and guard_modes == ["off"]
    assert "event=realtime skipped=--no-rt" in capsys.readouterr().err


@pytest.mark.parametrize("name", DAEMONS)
def test_bad_config_exits_2_naming_file_and_key_before_the_bus(name, tmp_path, capsys):
    main, config = DAEMONS[name]
    bad = tmp_path / config.name
    text = config.read_text()
    assert "  gc: freeze" in text
    bad.write_text(text.replace("  gc: freeze", "  gc: sometimes", 1))
    ch = chan()
    listener = can.Bus(interface="virtual", channel=ch)
    try:
        assert main(["--config", str(bad), "--interface", "virtual", "--channel", ch]) == 2
        assert listener.recv(0.05) is None
    finally:
        listener.shutdown()
    err = capsys.readouterr().err
    assert f"{bad}: realtime.gc: " in err and "sometimes" in err
    assert "event=bus_open" not in err


@pytest.mark.parametrize("name", DAEMONS)
@pytest.mark.parametrize("extra, code, needle", [
    (["--help"], 0, None),
    (["--no-such-flag"], 2, "unrecognized arguments: --no-such-flag"),
    (["--duration", "-1"], 2, "--duration: must be a positive number of seconds, got -1"),
    (["--log-level", "loud"], 2, "--log-level: "),
])
def test_command_line_exit_codes(name, extra, code, needle, capsys):
    main, config = DAEMONS[name]
    assert main(["--config", str(config), "--interface", "virtual", "--channel", chan(),
                 *extra]) == code
    if needle is not None:
        assert needle in capsys.readouterr().err


@pytest.mark.parametrize("name", DAEMONS)
def test_unopenable_bus_exits_2_naming_the_interface(name, capsys):
    main, config = DAEMONS[name]
    assert main(["--config", str(config), "--interface", "no-such-interface", "--channel", "x",
                 "--no-rt"]) == 2
    assert "cannot open CAN bus interface=no-such-interface" in capsys.readouterr().err


# ------------------------------------------------------------------ the skeleton itself
class Probe(daemon.Daemon):
    """A daemon whose hooks record what the skeleton did when; ``fail`` makes serve raise."""

    prog = "otsm-probe"
    logger_name = "otsm.probe"

    def __init__(self, fail: bool = False) -> None:
        self.fail = fail
        self.calls: list[str] = []

    def build_parser(self) -> argparse.ArgumentParser:
        p = argparse.ArgumentParser(prog=self.prog)
        for flag in ("--config", "--channel", "--interface"):
            p.add_argument(flag)
        p.add_argument("--log-level", default="info")
        p.add_argument("--duration", type=float)
        p.add_argument("--no-rt", action="store_true")
        return p

    def load_config(self, args):
        self.calls.append("load_config")
        if args.config == "bad":
            raise ConfigError("probe.yaml", "axis.node_id", "must be >= 0")
        return SimpleNamespace(bus=None, node_id=1, realtime=RealtimeConfig(enabled=False))

    def bus_options(self):
        self.calls.append("bus_options")
        return {}

    def prepare(self) -> None:
        self.calls.append("prepare")

    def serve(self) -> int:
        self.calls.append("serve")
        self.handler_during = signal.getsignal(signal.SIGTERM)
        self.notifier_during = self.notifier.enabled
        signal.raise_signal(signal.SIGTERM)  # the handler only sets the stop event
        self.stopped = self.stop.is_set()
        if self.fail:
            raise RuntimeError("loop bug")
        return 7

    def finish(self) -> None:
        self.calls.append("finish")

    def report(self, usage) -> None:
        self.calls.append("report")
        self.usage = usage
        self.bus_open_at_report = not self.bus._is_shutdown


def probe_main(p: Probe, *argv: str) -> int:
    return p.main(["--config", "good", "--interface", "virtual", "--channel", chan(), *argv])


def test_steps_run_in_order_and_signals_only_set_stop(tmp_path, monkeypatch):
    """The core is built before the real-time setup: a thread started by an import in prepare
    (numpy's OpenBLAS pool) must not inherit SCHED_FIFO."""
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "notify.sock"))
    p = Probe()
    real_setup = rt.setup_realtime

    def setup(cfg, log=None, system=None):
        p.calls.append("setup_realtime")
        return real_setup(cfg, log, system)  # realtime.enabled=false: changes nothing

    monkeypatch.setattr(rt, "setup_realtime", setup)
    before = signal.getsignal(signal.SIGTERM)
    assert probe_main(p) == 7  # serve's status is the exit status
    assert p.calls == ["load_config", "bus_options", "prepare", "setup_realtime", "serve",
                       "finish", "report"]
    assert p.stopped and p.handler_during is not before
    assert signal.getsignal(signal.SIGTERM) is before  # restored
    assert p.bus_open_at_report and p.bus._is_shutdown
    assert p.notifier_during and not p.notifier.enabled  # closed at the end
    assert set(p.usage) == {"cpu_percent", "wall_s"} and p.usage["wall_s"] >= 0


def test_a_loop_that_raises_still_finishes_reports_and_cleans_up():
    p = Probe(fail=True)
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(RuntimeError, match="loop bug"):
        probe_main(p)
    assert p.calls[-3:] == ["serve", "finish", "report"]
    assert signal.getsignal(signal.SIGTERM) is before
    assert p.bus._is_shutdown and not p.notifier.enabled


def test_config_error_exits_2_before_the_bus(capsys):
    p = Probe()
    assert p.main(["--config", "bad", "--interface", "virtual", "--channel", chan()]) == 2
    assert p.calls == ["load_config"]
    assert capsys.readouterr().err == "otsm-probe: error: probe.yaml: axis.node_id: must be >= 0\n"


def test_the_entry_points_are_the_daemons_mains():
    scripts = entry_points(group="console_scripts")
    assert scripts["otsm-controller"].load() is controller_cli.main
    assert scripts["otsm-plant"].load() is plant_cli.main
