"""``otsm-trace recover``: a SIGKILLed recorder's file -> a complete, indexed MCAP (host tests)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from otsm_tools.trace import cli as trace
from otsm_tools.trace.mcap_io import TraceReader, recover


def _killed_recording(out: Path) -> None:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "otsm_tools.trace", "record", "--out", str(out),
         "--self-test-rate", "4000", "--chunk-kib", "32"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    try:
        deadline = time.monotonic() + 60
        while not (out.exists() and out.stat().st_size >= 150_000):
            assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
            assert time.monotonic() < deadline, "the recorder wrote too little"
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)


@pytest.fixture(scope="module")
def killed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("recover") / "killed.mcap"
    _killed_recording(out)
    return out


def test_the_mcap_library_cannot_read_the_killed_file_but_reads_the_recovered_one(
        killed: Path, tmp_path: Path) -> None:
    with open(killed, "rb") as f, pytest.raises(Exception):  # noqa: B017, PT011
        list(make_reader(f).iter_messages())  # the issue: RecordLengthLimitExceeded
    reader = TraceReader(killed, warn=lambda _t: None)
    kept = [(m.topic, m.log_time, m.data) for m in reader.messages()]
    assert reader.status.truncated and reader.status.chunks >= 2 and kept
    out = tmp_path / "recovered.mcap"
    assert trace.main(["recover", str(killed), str(out)]) == 0
    with open(out, "rb") as f:
        got = [(ch.topic, m.log_time, m.data) for _s, ch, m in
               make_reader(f).iter_messages(log_time_order=False)]
    assert got == kept  # every message up to the last complete chunk, in file order
    with open(out, "rb") as f:
        in_time_order = [m.log_time for _s, _c, m in make_reader(f).iter_messages()]
    assert sorted(in_time_order) == in_time_order and len(in_time_order) == len(kept)
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.statistics.message_count == len(kept)
    assert {c.topic for c in summary.channels.values()} == {t for t, _, _ in kept}
    back = TraceReader(out)
    back.scan()
    assert back.status.complete and back.status.footer
    # the recorder's metadata is kept, and the file says where it came from
    assert back.metadata["recording"] == reader.metadata["recording"]
    rec = back.metadata["recovered"]
    assert rec["from"] == str(killed) and rec["messages"] == str(len(kept))
    assert rec["bytes_read"] == str(reader.status.good_bytes)


def test_info_suggests_recover_for_a_truncated_file_and_says_incomplete(
        killed: Path, tmp_path: Path, capsys) -> None:
    assert trace.main(["info", str(killed)]) == 0
    text = capsys.readouterr().out
    assert "TRUNCATED" in text and f"otsm-trace recover {killed}" in text
    assert "recording: incomplete: the recorder did not finish the file" in text
    out = tmp_path / "r.mcap"
    recover(killed, out)
    assert trace.main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "chunks, complete)" in text and "recording: incomplete: recovered from" in text
    assert "otsm-trace recover" not in text.split("recording:")[0]


def test_recover_refuses_to_overwrite_its_input_and_a_missing_file(killed: Path,
                                                                    capsys) -> None:
    size = killed.stat().st_size
    assert trace.main(["recover", str(killed), str(killed)]) == 2
    assert "must not be IN" in capsys.readouterr().err
    assert killed.stat().st_size == size
    assert trace.main(["recover", str(killed.parent / "nope.mcap"), "x.mcap"]) == 2
    assert "no such file" in capsys.readouterr().err
