"""Bus resolution (kwargs > CLI > env > config file), filters, error frames, clear open errors."""

from __future__ import annotations

import can
import pytest
from support.transport import virtual_channel as chan

from otsm_rt import codec
from otsm_rt.bus import BusOpenError, open_bus, resolve_bus, send_final
from otsm_rt.codec import MsgType
from otsm_rt.config import BusConfig

# ------------------------------------------------------------------------------ precedence
CFG = BusConfig(interface="socketcan", channel="can0", bitrate=500000,
                options={"fd": False, "rx_queue_size": 10})


def test_config_file_is_the_lowest_explicit_source():
    spec = resolve_bus(CFG, env={})
    assert (spec.interface, spec.channel) == ("socketcan", "can0")
    assert spec.kwargs == {"fd": False, "rx_queue_size": 10, "bitrate": 500000}
    assert spec.source == "config file"


def test_env_beats_config_file():
    spec = resolve_bus(CFG, env={"CAN_INTERFACE": "virtual", "CAN_CHANNEL": "vcan9"})
    assert (spec.interface, spec.channel) == ("virtual", "vcan9")
    assert "$CAN_INTERFACE" in spec.source and "$CAN_CHANNEL" in spec.source


def test_cli_beats_env_and_kwargs_beat_config_options():
    env = {"CAN_INTERFACE": "virtual", "CAN_CHANNEL": "vcan9"}
    spec = resolve_bus(CFG, interface="socketcan", channel="vcan1", env=env)
    assert (spec.interface, spec.channel) == ("socketcan", "vcan1")
    assert spec.source == "command line"
    spec = resolve_bus(CFG, interface="socketcan", channel="vcan1", env=env,
                       rx_queue_size=3, bitrate=1000000)
    assert spec.kwargs == {"fd": False, "rx_queue_size": 3, "bitrate": 1000000}
    assert "channel" not in spec.kwargs and "interface" not in spec.kwargs


def test_partial_sources_mix_and_say_so():
    spec = resolve_bus(BusConfig(interface="socketcan"), channel="vcan3", env={})
    assert (spec.interface, spec.channel) == ("socketcan", "vcan3")
    assert "config file" in spec.source and "command line" in spec.source


def test_nothing_configured_leaves_it_to_python_can():
    spec = resolve_bus(None, env={})
    assert spec.interface is None and spec.channel is None


# ------------------------------------------------------------------------------ opening
def test_open_virtual_filters_this_axis_and_keeps_error_frames():
    ch = chan()
    peer = can.Bus(interface="virtual", channel=ch)
    bus = open_bus(BusConfig(interface="virtual", channel=ch), node_id=3)
    try:
        mine = codec.encode(codec.Encoder(position=1.0, velocity=0.0), 3)
        other_axis = codec.encode(codec.Encoder(position=1.0, velocity=0.0), 4)
        emu_status = codec.encode(codec.EmulatorStatus(state=1, flags=0, missed_periods=0,
                                                       lateness_max_us=0), 3)
        err = can.Message(is_error_frame=True, arbitration_id=0x040, data=bytes(8),
                          is_extended_id=False)
        for m in (other_axis, emu_status, mine, err):
            peer.send(m)
        got = []
        while (m := bus.recv(0.05)) is not None:
            got.append(m)
        assert [m.arbitration_id for m in got if not m.is_error_frame] == [
            codec.frame_id(3, MsgType.ENCODER)]
        assert sum(m.is_error_frame for m in got) == 1
    finally:
        bus.shutdown()
        peer.shutdown()


def test_open_virtual_does_not_receive_own_messages():
    ch = chan()
    bus = open_bus(None, interface="virtual", channel=ch)
    try:
        bus.send(can.Message(arbitration_id=0x42, data=bytes(8), is_extended_id=False))
        assert bus.recv(0.02) is None
    finally:
        bus.shutdown()


def test_socketcan_failure_names_interface_channel_and_cause():
    with pytest.raises(BusOpenError) as ei:
        open_bus(BusConfig(interface="socketcan", channel="otsmnope0"), node_id=0)
    text = str(ei.value)
    assert "interface=socketcan" in text and "otsmnope0" in text
    # no CAN in this kernel (errno 97) or no such device (19): either way an actionable hint
    assert "kernel has no CAN support" in text or "no such CAN network interface" in text
    assert "uml_run" in text or "otsm-vcan" in text


def test_unknown_interface_is_a_clear_error():
    with pytest.raises(BusOpenError) as ei:
        open_bus(BusConfig(interface="nosuchbackend", channel="x"))
    assert "nosuchbackend" in str(ei.value)


def test_no_interface_anywhere_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.delenv("CAN_INTERFACE", raising=False)
    monkeypatch.delenv("CAN_CHANNEL", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setattr(can, "rc", {})
    if any(p.exists() for p in (tmp_path / ".canrc", tmp_path / ".can")):
        pytest.skip("a python-can config file exists")
    import os

    if os.path.exists("/etc/can.conf"):
        pytest.skip("/etc/can.conf configures python-can on this machine")
    with pytest.raises(BusOpenError) as ei:
        open_bus(None)
    assert "--interface" in str(ei.value)


# ------------------------------------------------------------------------------ shutdown
def test_send_final_delivers_in_order_on_virtual():
    ch = chan()
    peer = can.Bus(interface="virtual", channel=ch)
    bus = open_bus(None, interface="virtual", channel=ch)
    try:
        msgs = [can.Message(arbitration_id=0x100 + i, data=bytes([i] * 8), is_extended_id=False)
                for i in range(3)]
        assert send_final(bus, msgs) is True
        got = [peer.recv(0.1) for _ in range(3)]
        assert [m.arbitration_id for m in got] == [0x100, 0x101, 0x102]
    finally:
        bus.shutdown()
        peer.shutdown()


def test_send_final_on_a_dead_bus_reports_failure_without_raising():
    bus = open_bus(None, interface="virtual", channel=chan())
    bus.shutdown()
    assert send_final(bus, [can.Message(arbitration_id=1, data=bytes(8))]) is False
