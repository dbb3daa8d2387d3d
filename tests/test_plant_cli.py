"""``otsm-plant``: configuration merge, errors (exit 2, naming the key or flag), clean runs and
SIGTERM (exit 0, one final stats line) -- on python-can's ``virtual`` bus, so no CAN needed.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from otsm_rt.config import FaultConfig, HarmonicConfig
from otsm_rt.paths import config_dir
from plant_emulator import cli

ROOT = Path(__file__).resolve().parent.parent
PLANT_YAML = config_dir() / "plant.yaml"


def write_cfg(tmp_path: Path, *edits: tuple[str, str], name: str = "plant.yaml") -> Path:
    """A copy of the shipped plant.yaml with textual edits (old, new) applied."""
    text = PLANT_YAML.read_text()
    for old, new in edits:
        assert old in text, old
        text = text.replace(old, new, 1)
    p = tmp_path / name
    p.write_text(text)
    return p


def stats_of(text: str) -> dict[str, str]:
    lines = [ln for ln in text.splitlines() if ln.startswith("event=stats ")]
    assert len(lines) == 1, text
    return dict(kv.split("=", 1) for kv in lines[0].split()[1:])


def args_for(*argv: str):
    return cli.build_parser().parse_args(list(argv))


# ---------------------------------------------------------------------------------------------
# Configuration: the scenario/config merge
def test_config_alone_is_the_whole_configuration(tmp_path):
    p = write_cfg(tmp_path, ("node_id: 0", "node_id: 5"), ("drop_fraction: 0.0",
                                                           "drop_fraction: 0.25"))
    cfg, scenario = cli.build_config(args_for("--config", str(p)))
    assert scenario is None
    assert cfg.node_id == 5 and cfg.faults.drop_fraction == 0.25
    assert cfg.integrator == "zoh" and [t.term for t in cfg.perturbations] == ["friction"]


def test_scenario_supplies_the_physics_config_the_deployment(tmp_path):
    p = write_cfg(tmp_path, ("node_id: 0", "node_id: 0"), ("mass: 0.1", "mass: 0.7"),
                  ("drop_fraction: 0.0", "drop_fraction: 0.25"),
                  ("status_rate_hz: 20.0", "status_rate_hz: 50.0"),
                  ("channel: vcan0", "channel: can7"), ("priority: 80", "priority: 42"),
                  ("seed: 0", "seed: 99"))
    cfg, scenario = cli.build_config(args_for("--config", str(p), "--scenario", "harmonic"))
    assert scenario == "harmonic"
    # from the scenario
    assert cfg.mass == 0.1 and cfg.integrator == "euler"
    assert cfg.perturbations == (HarmonicConfig(amplitude=0.5, omega=20.0, phase=0.0),)
    assert (cfg.initial_position, cfg.initial_velocity) == (-1.0, 0.0)
    assert cfg.seed == 0 and cfg.period_s == 1e-3
    # from --config
    assert cfg.faults.drop_fraction == 0.25 and cfg.status_rate_hz == 50.0
    assert cfg.bus.channel == "can7" and cfg.realtime.priority == 42
    assert "harmonic.yaml" in cfg.source and str(p) in cfg.source


def test_set_is_routed_to_the_scenario_or_the_config(tmp_path):
    p = write_cfg(tmp_path)
    cfg, _ = cli.build_config(args_for(
        "--config", str(p), "--scenario", "harmonic",
        "--set", "perturbation.harmonic.amplitude=0.3",
        "--set", "plant.initial.position=0.5",
        "--set", "faults.delay_periods=2",
        "--set", "plant.debug_frames=false",
        "--period-us", "500"))
    assert cfg.perturbations[0].amplitude == 0.3
    assert cfg.initial_position == 0.5
    assert cfg.faults.delay_periods == 2
    assert cfg.debug_frames is False
    assert cfg.period_s == 5e-4


def test_fault_flags_override_the_faults_section(tmp_path):
    p = write_cfg(tmp_path, ("corrupt_crc_fraction: 0.0", "corrupt_crc_fraction: 0.5"))
    cfg, _ = cli.build_config(args_for(
        "--config", str(p), "--drop", "0.1", "--delay", "3", "--repeat-counter", "0.2",
        "--silent-at", "1.5", "--silent-for", "0.5", "--flood-rate", "100",
        "--flood-id", "0x123", "--ignore-commands", "--no-rt"))
    assert cfg.faults == FaultConfig(drop_fraction=0.1, delay_periods=3,
                                     corrupt_crc_fraction=0.5, repeat_counter_fraction=0.2,
                                     silent_at_s=1.5, silent_for_s=0.5, flood_rate_hz=100.0,
                                     flood_id=0x123, ignore_commands=True)
    assert cfg.realtime.enabled is False


def test_period_from_the_command_line_is_revalidated(tmp_path):
    """status_rate_hz (from --config) must not exceed the tick rate of the merged period."""
    p = write_cfg(tmp_path, ("status_rate_hz: 20.0", "status_rate_hz: 800.0"))
    with pytest.raises(cli.ConfigError) as e:
        cli.build_config(args_for("--config", str(p), "--scenario", "none",
                                  "--period-us", "2000"))
    assert e.value.key == "status_rate_hz"


# ---------------------------------------------------------------------------------------------
# Errors: exit 2, the message names the file and key (or the flag)
@pytest.mark.parametrize("edits,extra,needle", [
    ((("mass: 0.1", "# mass gone"),), [], "plant.yaml: mass: required key is missing"),
    ((("drop_fraction: 0.0", "drop_fraction: 2"),), [], "faults.drop_fraction"),
    ((("integrator: zoh", "integrator: rk4"),), [], "integrator"),
    ((("flood_id: 0x7FF", "flood_id: 0x800"),), [], "faults.flood_id"),
    ((("node_id: 0", "node_id: 64"),), [], "axis.node_id"),
    ((), ["--set", "faults.dorp_fraction=0.1"], "faults.dorp_fraction"),
    ((), ["--drop", "1.5"], "--drop"),
    ((), ["--delay", "-1"], "--delay"),
    ((), ["--silent-for", "1"], "--silent-for: needs --silent-at"),
    ((), ["--period-us", "0"], "--period-us"),
    ((), ["--scenario", "frictoin"], "did you mean 'friction'"),
    ((), ["--scenario", "harmonic", "--set", "perturbation.harmonic.amplitude=1.5"],
     "plant.perturbation"),
    ((), ["--duration", "-3"], "--duration"),
    ((), ["--log-level", "loud"], "--log-level"),
])
def test_bad_configuration_exits_2_naming_the_key(tmp_path, capsys, edits, extra, needle):
    p = write_cfg(tmp_path, *edits)
    rc = cli.main(["--config", str(p), "--interface", "virtual", "--channel", "bad", "--no-rt",
                   "--duration", "0.01", *extra])
    err = capsys.readouterr()
    assert rc == 2
    assert needle in err.err
    assert "event=stats" not in err.out  # never started


def test_missing_config_file_exits_2(tmp_path, capsys):
    rc = cli.main(["--config", str(tmp_path / "nope.yaml"), "--interface", "virtual"])
    assert rc == 2
    assert "nope.yaml: (file): no such file" in capsys.readouterr().err


def test_usage_error_exits_2(capsys):
    assert cli.main(["--config"]) == 2
    assert cli.main(["--help"]) == 0


def test_bus_that_cannot_open_exits_2(tmp_path, capsys):
    rc = cli.main(["--config", str(write_cfg(tmp_path)), "--interface", "no-such-interface",
                   "--channel", "x", "--no-rt", "--duration", "0.01"])
    assert rc == 2
    assert "cannot open CAN bus interface=no-such-interface" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# Running
def test_duration_run_exits_0_with_one_stats_line(tmp_path, capsys):
    p = write_cfg(tmp_path)
    rc = cli.main(["--config", str(p), "--scenario", "friction", "--interface", "virtual",
                   "--channel", "cli-run", "--duration", "0.3", "--no-rt", "--drop", "0.5",
                   "--log-level", "warning"])
    out = capsys.readouterr().out
    assert rc == 0
    st = stats_of(out)
    # grid time, whatever the machine did: every grid point up to the end was either a tick
    # or missed (a late last tick may overshoot the end by its missed periods)
    ticks, missed = int(st["ticks"]), int(st["missed_periods"])
    assert ticks <= 300 <= ticks + missed
    if missed == 0:
        assert ticks == 300
    for key in ("lateness_p50_us", "lateness_p99_us", "lateness_p999_us", "lateness_max_us",
                "commands_applied", "timeouts", "injected_drop", "injected_flood"):
        assert key in st
    assert int(st["injected_drop"]) > 0
    assert st["state"] == "STOPPED" and st["last_state"] == "COMMAND_TIMEOUT"


def _notify_socket(tmp_path: Path) -> tuple[socket.socket, str]:
    path = str(tmp_path / "notify.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.settimeout(0.2)
    return s, path


def _wait_for(sock: socket.socket, proc: subprocess.Popen, wanted: str, timeout: float
              ) -> list[str]:
    got: list[str] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            got.extend(sock.recv(4096).decode().splitlines())
        except TimeoutError:
            pass
        if wanted in got:
            return got
        if proc.poll() is not None:
            break
    raise AssertionError(f"no {wanted} from otsm-plant (got {got}, rc {proc.poll()})")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_cleanly_with_exit_0_and_the_final_stats_line(tmp_path, sig):
    """A separate process on its own virtual bus (virtual does not cross processes: the
    emulator simply runs alone): READY=1 over sd_notify, then the signal -> exit 0, STOPPING=1
    and exactly one stats line on stdout."""
    p = write_cfg(tmp_path)
    sock, path = _notify_socket(tmp_path)
    env = dict(os.environ, NOTIFY_SOCKET=path, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "plant_emulator", "--config", str(p), "--scenario", "binary",
         "--interface", "virtual", "--channel", "sigterm", "--no-rt", "--corrupt-crc", "0.1"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        msgs = _wait_for(sock, proc, "READY=1", timeout=30)
        time.sleep(0.3)  # let it tick
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=20)
        try:
            msgs += sock.recv(4096).decode().splitlines()
        except TimeoutError:
            pass
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sock.close()
    assert proc.returncode == 0, err
    assert "STOPPING=1" in msgs
    assert any(m.startswith("STATUS=running node=0") for m in msgs)
    st = stats_of(out)
    assert int(st["ticks"]) > 0
    assert re.fullmatch(r"\d+(\.\d+)?", st["lateness_p999_us"])
    assert int(st["injected_corrupt_crc"]) > 0
    assert "event=start" in err and "scenario=binary" in err
