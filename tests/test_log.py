"""otsm_rt.log: logfmt events, journald priority prefixes, timestamps off under systemd."""

from __future__ import annotations

import io
import logging
import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from otsm_rt import log as olog


@pytest.fixture(autouse=True)
def _restore_root_logger():
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for h in list(root.handlers):
        if h not in handlers:
            root.removeHandler(h)
    root.setLevel(level)
    olog._handler = None


_ESC = {"n": "\n", "r": "\r", "t": "\t", '"': '"', "\\": "\\"}


def parse_logfmt(line: str) -> dict[str, str]:
    """Reference logfmt parser: key=bare or key="quoted" with backslash escapes."""
    out: dict[str, str] = {}
    i, n = 0, len(line)
    while i < n:
        if line[i] == " ":
            i += 1
            continue
        j = line.index("=", i)
        key = line[i:j]
        i = j + 1
        if i < n and line[i] == '"':
            i += 1
            buf = []
            while line[i] != '"':
                if line[i] == "\\":
                    nxt = line[i + 1]
                    if nxt == "x":
                        buf.append(chr(int(line[i + 2:i + 4], 16)))
                        i += 4
                        continue
                    buf.append(_ESC[nxt])
                    i += 2
                    continue
                buf.append(line[i])
                i += 1
            i += 1
            value = "".join(buf)
        else:
            j = line.find(" ", i)
            j = n if j < 0 else j
            value = line[i:j]
            i = j
        out[key] = value
    return out


def test_event_line_shape():
    buf = io.StringIO()
    olog.configure("debug", journald=True, stream=buf)
    log = olog.get_logger("otsm.test")
    olog.event(log, "feedback_timeout", axis=0, periods=3, reason="no encoder frame", ok=False)
    line = buf.getvalue()
    assert line.count("\n") == 1
    assert line == ('<6>otsm.test: event=feedback_timeout axis=0 periods=3 '
                    'reason="no encoder frame" ok=false\n')


@pytest.mark.parametrize(("value", "text"), [
    ("plain", "plain"),
    ("two words", '"two words"'),
    ("", '""'),
    ('say "hi"', r'"say \"hi\""'),
    ("a=b", '"a=b"'),
    ("back\\slash", r'"back\\slash"'),
    ("line1\nline2", r'"line1\nline2"'),
    ("bell\x07", r'"bell\x07"'),
    (None, "null"),
    (True, "true"),
    (False, "false"),
    (3, "3"),
    (0.1, "0.1"),
    (float("nan"), "nan"),
    (float("-inf"), "-inf"),
    ((1, 2, 3), "1,2,3"),
    ({3, 1}, "1,3"),
])
def test_format_value(value, text):
    assert olog.format_value(value) == text


def test_values_never_break_the_line_or_the_pairs():
    """A hostile value (newline, '=', quotes) must stay one field of one line."""
    s = olog.format_fields("x", detail='a\nb=c "d"', n=1)
    assert "\n" not in s
    assert parse_logfmt(s) == {"event": "x", "detail": 'a\nb=c "d"', "n": "1"}


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(st.from_regex(r"[a-z][a-z0-9_]{0,10}", fullmatch=True),
                       st.text(alphabet=st.characters(max_codepoint=0x2FF)),
                       max_size=6))
def test_logfmt_round_trip(fields):
    fields.pop("event", None)
    line = olog.format_fields("ev", **fields)
    assert parse_logfmt(line) == {"event": "ev", **fields}


def test_disabled_level_does_not_format():
    class Loud:
        def __str__(self):
            raise AssertionError("formatted although the level is disabled")

    buf = io.StringIO()
    olog.configure("info", journald=False, stream=buf)
    olog.event(olog.get_logger("otsm.test"), "noise", level=logging.DEBUG, v=Loud())
    assert buf.getvalue() == ""


@pytest.mark.parametrize(("level", "prio"), [
    ("debug", 7), ("info", 6), (logging.WARNING, 4), ("error", 3), ("critical", 2),
])
def test_journald_priority_prefix(level, prio):
    buf = io.StringIO()
    olog.configure("debug", journald=True, stream=buf)
    olog.event(olog.get_logger("otsm.t"), "e", level=level, a=1)
    assert buf.getvalue() == f"<{prio}>otsm.t: event=e a=1\n"


def test_journald_traceback_lines_keep_priority():
    buf = io.StringIO()
    olog.configure("info", journald=True, stream=buf)
    try:
        raise RuntimeError("boom")
    except RuntimeError:
        olog.get_logger("otsm.t").exception("%s", olog.format_fields("crash"))
    lines = buf.getvalue().splitlines()
    assert len(lines) > 2
    assert lines[0] == "<3>otsm.t: event=crash"
    assert all(line.startswith("<3>") for line in lines)
    assert "RuntimeError: boom" in lines[-1]


def test_plain_format_has_iso_timestamp_and_level():
    buf = io.StringIO()
    olog.configure("info", journald=False, stream=buf)
    olog.event(olog.get_logger("otsm.t"), "started", level="warning", axis=1)
    line = buf.getvalue().rstrip("\n")
    assert re.fullmatch(
        r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z WARNING otsm\.t: event=started axis=1", line)


@pytest.mark.parametrize(("env", "expected"), [
    ({}, False),
    ({"JOURNAL_STREAM": "8:12345"}, True),
    ({"INVOCATION_ID": "0123456789abcdef"}, True),
    ({"JOURNAL_STREAM": ""}, False),
])
def test_under_systemd(env, expected):
    assert olog.under_systemd(env) is expected


def test_configure_auto_detects_journald(monkeypatch):
    buf = io.StringIO()
    monkeypatch.delenv("JOURNAL_STREAM", raising=False)
    monkeypatch.setenv("INVOCATION_ID", "abc")
    olog.configure("info", stream=buf)
    olog.event(olog.get_logger("otsm.t"), "x")
    assert buf.getvalue() == "<6>otsm.t: event=x\n"
    buf2 = io.StringIO()
    monkeypatch.delenv("INVOCATION_ID")
    olog.configure("info", stream=buf2)
    olog.event(olog.get_logger("otsm.t"), "x")
    assert re.match(r"\d{4}-\d\d-\d\dT", buf2.getvalue())


def test_configure_is_idempotent():
    buf = io.StringIO()
    olog.configure("info", journald=True, stream=io.StringIO())
    olog.configure("info", journald=True, stream=buf)
    olog.event(olog.get_logger("otsm.t"), "once")
    ours = [h for h in logging.getLogger().handlers
            if isinstance(h.formatter, olog.JournaldFormatter | olog.PlainFormatter)]
    assert len(ours) == 1
    assert buf.getvalue().count("event=once") == 1


@pytest.mark.parametrize("bad", ["loud", "", True, None])
def test_bad_level_is_a_clear_error(bad):
    with pytest.raises((ValueError, TypeError)) as ei:
        olog.configure(bad, journald=True, stream=io.StringIO())
    assert "level" in str(ei.value)


def test_parse_level():
    assert olog.parse_level("WARNING") == logging.WARNING
    assert olog.parse_level(" warn ") == logging.WARNING
    assert olog.parse_level(15) == 15
