"""``otsm-trace``: record the bus to MCAP, report latency/jitter, plot, replay, info, export.

Subcommands (``otsm-trace <cmd> --help`` for the options):

* ``record``  every frame on the bus -> MCAP (``/can/raw``, decoded ``/axisN/...`` channels with
  derived fields, ``/can/rejected``, ``/log`` in foxglove.Log form, metadata) -- see
  :mod:`otsm_tools.trace.record`;
* ``report``  reaction latency, encoder period jitter, missed periods, rejects, bus load, the
  nodes' own counters; ``--json``, ``--plot DIR`` -- see :mod:`otsm_tools.trace.report`;
* ``plot``    the paper's phase portrait and time series from a run;
* ``replay``  recorded frames back onto a bus with their original relative timing;
* ``info``    channels, counts, duration, metadata, whether the recording is complete;
* ``export``  python-can CSV, candump log, or CSV with the receive gate's verdict per frame;
* ``recover`` a file its recorder did not finish (SIGKILL, power loss) -> a complete, indexed
  MCAP with every message up to the last complete chunk.
* ``convert`` MCAP <-> any python-can log format (``.log`` candump -L, ``.asc``, ``.blf``,
  ``.trc``, ``.csv``), by suffix -- every reader above also takes those logs
  (:mod:`otsm_tools.trace.source`);
* ``dbc``     a DBC for several axes -- see :mod:`otsm_tools.trace.dbc`.

Exit status: 0 success, 1 runtime failure, 2 bad input (missing/not-MCAP file, bad option,
bad config, bus that cannot be opened).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any

from otsm_tools.trace.mcap_io import DEFAULT_CHUNK_SIZE, TraceError

PROG = "otsm-trace"


def _err(msg: str) -> None:
    print(f"{PROG}: error: {msg}", file=sys.stderr)


def _progress(args: argparse.Namespace) -> bool | None:
    return True if getattr(args, "progress", False) else None


# ----------------------------------------------------------------------------------- record


def cmd_record(args: argparse.Namespace) -> int:
    from otsm_tools.trace import record as tr

    try:
        meta = tr.parse_meta(args.meta or [])
    except ValueError as exc:
        _err(str(exc))
        return 2
    configs = []
    try:
        for f in args.config or []:
            configs.append(tr.load_config_file(f))
        if args.scenario:
            from otsm_rt import config

            try:
                path = config.scenario_path(args.scenario)
            except config.ConfigError as exc:
                raise tr.RecordConfigError(str(exc)) from exc
            configs.append(tr.load_config_file(path))
    except tr.RecordConfigError as exc:
        _err(str(exc))
        return 2
    if args.duration is not None and not args.duration > 0:
        _err(f"--duration must be > 0 seconds, got {args.duration}")
        return 2
    if not args.rcvbuf_mib > 0:
        _err(f"--rcvbuf-mib must be > 0, got {args.rcvbuf_mib}")
        return 2
    if args.priority is not None and not 1 <= args.priority <= 99:
        _err(f"--priority must be a SCHED_FIFO priority 1..99, got {args.priority}")
        return 2
    bus = None
    if args.self_test_rate is not None:
        try:
            source: Any = tr.SelfTestSource(args.self_test_rate, count=args.self_test_count)
        except ValueError as exc:
            _err(str(exc))
            return 2
        interface, channel = "self-test", f"{args.self_test_rate:g} frames/s"
    else:
        from otsm_rt.bus import BusOpenError

        try:
            bus, source = tr.open_source(args.interface, args.channel, args.timestamps,
                                         rcvbuf=int(args.rcvbuf_mib * (1 << 20)))
        except BusOpenError as exc:
            _err(str(exc))
            return 2
        interface = args.interface or type(bus).__name__
        channel = args.channel or getattr(bus, "channel_info", "")
    try:
        # Before the receive thread exists, so both threads run at the recorder's priority.
        # The synthetic self-test source keeps the normal policy unless --priority asks.
        keep = args.no_rt or (args.self_test_rate is not None and args.priority is None)
        realtime = tr.setup_priority(None if keep else (
            args.priority if args.priority is not None else tr.default_priority(configs)))
        try:
            rec = tr.Recorder(args.out, source=source, interface=interface, channel=channel,
                              duration_s=args.duration, configs=configs, meta=meta,
                              chunk_size=args.chunk_kib * 1024, compression=args.compression,
                              queue_max=args.queue, poll_s=args.poll_ms / 1000.0,
                              drain_s=args.drain_s, realtime=realtime)
        except (TraceError, ValueError) as exc:
            _err(str(exc))
            return 2
        live = None
        if args.live is not None:
            from otsm_tools.trace.live import LiveServer, LiveUnavailable

            try:
                live = LiveServer(args.live_host, args.live)
            except (LiveUnavailable, OSError) as exc:
                rec.writer.abort()
                _err(str(exc))
                return 2
            rec.writer.attach_tap(live)
            print(f"{PROG} record: live view on {live.url()} (Foxglove: Open connection -> "
                  "Foxglove WebSocket; layout config/foxglove-layout.json)", file=sys.stderr,
                  flush=True)
        notify = tr.notifier()
        print(f"{PROG} record: {interface} {channel} -> {args.out}"
              + (f" for {args.duration:g} s" if args.duration else " until SIGINT/SIGTERM"),
              file=sys.stderr, flush=True)
        print(f"{PROG} record: scheduling {realtime['sched']}/{realtime['priority']} "
              f"(asked for {realtime['requested']})" + _rcvbuf_text(source),
              file=sys.stderr, flush=True)
        if notify is not None:
            notify.ready(f"recording {channel} -> {args.out}")
        try:
            result = rec.run()
        finally:
            if live is not None:
                live.close()
                print(f"{PROG} record: {live.summary()}", file=sys.stderr, flush=True)
        if notify is not None:
            notify.stopping(result.summary())
    finally:
        if bus is not None:
            bus.shutdown()
    print(result.summary(), file=sys.stderr, flush=True)
    if result.error:
        _err(result.error)
    if not result.complete:
        print(f"{PROG} record: WARNING: the trace is incomplete: {result.incomplete_why}",
              file=sys.stderr)
    if args.json:
        import dataclasses

        print(json.dumps(dataclasses.asdict(result) | {
            "drops": result.drops, "complete": result.complete,
            "incomplete_why": result.incomplete_why, "realtime": realtime}))
    return 1 if result.error else 0


def _rcvbuf_text(source: Any) -> str:
    """``; receive buffer N bytes granted (how, ~S s of a full bus)`` for a socket source."""
    from otsm_tools.trace.record import seconds_buffered

    got = getattr(source, "rcvbuf", None)
    if not got:
        return ""
    return (f"; receive buffer {got} bytes granted ({source.rcvbuf_how}; ~"
            f"{seconds_buffered(got):.1f} s of a fully loaded 1 Mbit/s bus)")


# ----------------------------------------------------------------------------------- report


def cmd_report(args: argparse.Namespace) -> int:
    from otsm_tools.trace.report import format_text, report_dict, to_json

    if not args.bitrate > 0:
        _err(f"--bitrate must be > 0, got {args.bitrate}")
        return 2
    rep = report_dict(args.trace, bitrate=args.bitrate, progress=_progress(args),
                      keep_series=bool(args.plot))
    if args.plot:
        from otsm_tools.trace.plot import report_plots

        paths = report_plots(rep, args.plot)
        rep["plots"] = [str(p) for p in paths]
    if args.json:
        print(to_json(rep))
    else:
        print(format_text(rep))
        for p in rep.get("plots", []):
            print(f"plot: {p}")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from otsm_tools.trace.plot import paper_plots

    try:
        cfg = None
        if args.config:
            from otsm_rt import config

            cfg = config.load_controller_config(args.config)
        from otsm_tools.trace.source import NO_METADATA_NOTE, is_mcap, log_suffix

        if log_suffix(args.trace) and not is_mcap(args.trace):
            print(f"{PROG} plot: note: {NO_METADATA_NOTE}", file=sys.stderr)
        paths = paper_plots(args.trace, args.out, node=args.node, alpha=args.alpha,
                            zoom=args.zoom, progress=_progress(args), config=cfg)
    except (ValueError, OSError) as exc:
        _err(str(exc))
        return 2
    for p in paths:
        print(p)
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from otsm_rt.bus import BusOpenError
    from otsm_tools.trace.replay import run_replay

    if not args.speed > 0:
        _err(f"--speed must be > 0, got {args.speed}")
        return 2
    try:
        res = run_replay(args.trace, args.interface, args.channel, args.speed, args.ids,
                         _progress(args), loop=args.loop)
    except BusOpenError as exc:
        _err(str(exc))
        return 2
    except ValueError as exc:
        _err(str(exc))
        return 2
    print(res.summary(), file=sys.stderr)
    if args.json:
        import dataclasses

        print(json.dumps(dataclasses.asdict(res)))
    return 0 if res.failed == 0 else 1


# ----------------------------------------------------------------------------------- info


def info_dict(path: str | Path, progress: bool | None = None) -> dict[str, Any]:
    """Channels (topic, schema, count, first/last), duration, metadata and file integrity."""
    from otsm_tools.trace.source import NO_METADATA_NOTE, open_trace, trace_recording_state

    reader = open_trace(path, progress=progress)
    st = reader.scan()
    channels = []
    t0 = t1 = None
    total = 0
    for ch in sorted(reader.channels.values(), key=lambda c: c.topic):
        total += ch.count
        if ch.first_ns is not None:
            t0 = ch.first_ns if t0 is None else min(t0, ch.first_ns)
            t1 = ch.last_ns if t1 is None else max(t1, ch.last_ns)
        span = ((ch.last_ns or 0) - (ch.first_ns or 0)) / 1e9
        channels.append({
            "topic": ch.topic, "schema": ch.schema_name, "encoding": ch.message_encoding,
            "count": ch.count,
            "rate_hz": round((ch.count - 1) / span, 3) if ch.count > 1 and span > 0 else None,
        })
    rec = trace_recording_state(reader)
    is_log = getattr(reader, "is_log", False)
    return {
        "path": str(path),
        "format": reader.format if is_log else "mcap",
        "note": NO_METADATA_NOTE if is_log else "",
        "bytes": st.file_bytes,
        "recording": rec.label(),
        "recording_complete": rec.complete,
        "recorder_lost": rec.lost,
        "complete": st.complete,
        "footer": st.footer,
        "truncated": st.truncated,
        "detail": st.detail,
        "library": st.library,
        "chunks": st.chunks,
        "messages": total,
        "start_utc": _iso(t0),
        "end_utc": _iso(t1),
        "duration_s": round((t1 - t0) / 1e9, 6) if t0 is not None and t1 is not None else 0.0,
        "channels": channels,
        "metadata": reader.metadata,
    }


def _iso(t_ns: int | None) -> str | None:
    if t_ns is None:
        return None
    return datetime.fromtimestamp(t_ns / 1e9, UTC).isoformat(timespec="microseconds")


def cmd_info(args: argparse.Namespace) -> int:
    info = info_dict(args.trace, _progress(args))
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    state = "complete" if info["complete"] else f"TRUNCATED: {info['detail']}"
    print(f"file:     {info['path']} ({info['bytes']} bytes, {info['chunks']} chunks, {state})")
    print(f"recording: {info['recording']}")
    if info["note"]:
        print(f"note:     {info['note']}")
    if info["truncated"]:
        print(f"hint:     `{PROG} recover {info['path']} OUT.mcap` rewrites what it holds as a "
              "complete, indexed MCAP that every MCAP reader opens")
    print(f"time:     {info['start_utc']} .. {info['end_utc']} ({info['duration_s']:.3f} s)")
    print(f"messages: {info['messages']}")
    print("channels:")
    for c in info["channels"]:
        rate = f"{c['rate_hz']:.1f} Hz" if c["rate_hz"] else "-"
        print(f"  {c['topic']:28s} {c['schema']:24s} {c['count']:>10d}  {rate}")
    print("metadata:")
    for name, rec in info["metadata"].items():
        print(f"  {name}:")
        for k, v in rec.items():
            lines = str(v).splitlines() or [""]
            shown = lines[0] if len(lines[0]) <= 90 else lines[0][:87] + "..."
            more = f"  ({len(lines)} lines)" if len(lines) > 1 else ""
            print(f"    {k}: {shown}{more}")
    return 0


# ----------------------------------------------------------------------------------- recover


def cmd_recover(args: argparse.Namespace) -> int:
    from otsm_tools.trace.mcap_io import recover

    res = recover(args.trace, args.out, compression=args.compression,
                  progress=_progress(args), warn=lambda _t: None)
    st = res.status
    how = ("the file was complete; copied" if st.complete else
           f"cut at byte {st.good_bytes} of {st.file_bytes} ({st.detail})")
    print(f"{PROG} recover: {res.messages} messages on {res.channels} channels -> {res.out} "
          f"({how}); every message up to the last complete chunk, indexed", file=sys.stderr)
    return 0


# ----------------------------------------------------------------------------------- export


def candump_line(t_ns: int, channel: str, msg: Any) -> str:
    """One line of can-utils' log format: ``(1699999999.123456) vcan0 123#DEADBEEF``."""
    sec, nsec = divmod(t_ns, 1_000_000_000)
    aid = msg.arbitration_id
    if msg.is_error_frame:
        ident = f"{aid | 0x20000000:08X}"
    elif msg.is_extended_id:
        ident = f"{aid:08X}"
    else:
        ident = f"{aid:03X}"
    data = bytes(msg.data).hex().upper()
    if msg.is_fd:
        flags = (1 if msg.bitrate_switch else 0) | (2 if msg.error_state_indicator else 0)
        body = f"{ident}##{flags:X}{data}"
    elif msg.is_remote_frame:
        body = f"{ident}#R{msg.dlc if msg.dlc else ''}"
    else:
        body = f"{ident}#{data}"
    return f"({sec}.{nsec // 1000:06d}) {channel} {body}"


def export(path: str, fmt: str, out: IO[str], topic: str | None = None,
           channel: str | None = None, progress: bool | None = None) -> int:
    """Write ``path`` to ``out`` as python-can CSV (``csv``), a candump log, or a CSV of raw
    frames with the gate's verdict per frame (``csv-verdict``; with ``topic``: the fields of one
    decoded topic); returns the number of rows/lines."""
    from otsm_tools.trace.frames import Gate, iter_raw
    from otsm_tools.trace.source import open_trace

    reader = open_trace(path, progress=progress)
    n = 0
    if fmt == "csv":
        if topic:
            raise ValueError("--topic applies to --format csv-verdict only")
        import can

        w_pc = can.CSVWriter(out)  # python-can's CSV: can.CSVReader / can.LogReader read it
        for t_ns, msg in iter_raw(reader):
            msg.timestamp = t_ns / 1e9
            w_pc.on_message_received(msg)
            n += 1
        out.flush()
        return n
    if fmt == "candump":
        if topic:
            raise ValueError("--topic applies to --format csv-verdict only")
        chan = channel
        for t_ns, msg in iter_raw(reader):
            if chan is None:
                chan = (reader.metadata.get("recording") or {}).get("channel") or "can0"
                if " " in chan:
                    chan = "can0"
            out.write(candump_line(t_ns, chan, msg) + "\n")
            n += 1
        return n
    if topic:
        writer = None
        for m in reader.messages((topic,)):
            d = json.loads(m.data)
            flat = {"time_s": f"{m.log_time / 1e9:.9f}"}
            for k, v in d.items():
                if isinstance(v, dict):
                    for k2, v2 in v.items():
                        flat[f"{k}.{k2}"] = v2
                else:
                    flat[k] = v
            if writer is None:
                writer = csv.DictWriter(out, fieldnames=list(flat), extrasaction="ignore")
                writer.writeheader()
            writer.writerow(flat)
            n += 1
        if writer is None:
            known = sorted(c.topic for c in reader.channels.values())
            raise ValueError(f"{path}: no messages on topic {topic!r} (topics: {', '.join(known)})")
        return n
    gate = Gate()
    w = csv.writer(out)
    w.writerow(["time_s", "id", "extended", "remote", "error", "fd", "dlc", "data", "node",
                "type", "counter", "verdict", "detail"])
    for t_ns, msg in iter_raw(reader):
        frame, reason, detail, _stage = gate.judge(msg)
        node = msg.arbitration_id >> 5 if not msg.is_extended_id and not msg.is_error_frame \
            else ""
        w.writerow([f"{t_ns / 1e9:.9f}", f"0x{msg.arbitration_id:03X}", int(msg.is_extended_id),
                    int(msg.is_remote_frame), int(msg.is_error_frame), int(msg.is_fd), msg.dlc,
                    bytes(msg.data).hex().upper(), node,
                    type(frame).__name__ if frame is not None else "",
                    frame.counter if frame is not None else "",
                    reason.name if reason is not None else "ok", detail])
        n += 1
    return n


def cmd_export(args: argparse.Namespace) -> int:
    try:
        if args.out:
            with open(args.out, "w", newline="") as f:
                n = export(args.trace, args.format, f, args.topic, args.channel_name,
                           _progress(args))
            print(f"{PROG} export: {n} rows -> {args.out}", file=sys.stderr)
        else:
            export(args.trace, args.format, sys.stdout, args.topic, args.channel_name,
                   _progress(args))
    except ValueError as exc:
        _err(str(exc))
        return 2
    except BrokenPipeError:
        return 0
    return 0


# ----------------------------------------------------------------------------------- convert


def cmd_convert(args: argparse.Namespace) -> int:
    from otsm_tools.trace import record as tr
    from otsm_tools.trace.convert import convert

    try:
        configs = [tr.load_config_file(f) for f in args.config or []]
        res = convert(args.trace, args.out, configs=configs, progress=_progress(args))
    except (tr.RecordConfigError, ValueError) as exc:
        _err(str(exc))
        return 2
    print(f"{PROG} convert: {res.frames} frames, {res.source} ({res.source_format}) -> "
          f"{res.out} ({res.out_format})", file=sys.stderr)
    return 0


# ----------------------------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True, metavar="command")

    def common(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--progress", action="store_true",
                        help="show progress on stderr even when it is not a terminal")

    r = sub.add_parser("record", help="record the bus to an MCAP file")
    r.add_argument("--channel", help="CAN channel (e.g. vcan0); default: $CAN_CHANNEL / "
                   "python-can config")
    r.add_argument("--interface", help="python-can interface (socketcan, virtual, ...)")
    r.add_argument("--out", required=True, help="MCAP file to write")
    r.add_argument("--duration", type=float, help="stop after S seconds (default: on signal)")
    r.add_argument("--meta", action="append", metavar="KEY=VALUE",
                   help="extra metadata (repeatable)")
    r.add_argument("--config", action="append", metavar="FILE",
                   help="controller/plant/scenario YAML recorded as metadata; the controller "
                   "config sets alpha/m/U/set-point for the derived s (repeatable)")
    r.add_argument("--scenario", help="a scenario name or file (as --config)")
    r.add_argument("--chunk-kib", type=int, default=DEFAULT_CHUNK_SIZE // 1024,
                   help="MCAP chunk size in KiB: a killed recorder loses at most one "
                   "(default %(default)s)")
    r.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd")
    r.add_argument("--queue", type=int, default=200_000,
                   help="receive queue bound in frames; beyond it frames are dropped and counted")
    r.add_argument("--poll-ms", type=float, default=5.0,
                   help="wake the receive and writer threads every N ms and take every frame "
                   "queued (kernel timestamps keep their accuracy; fewer wake-ups leave the "
                   "CPU to real-time loops); 0 = wake per frame (default %(default)s)")
    r.add_argument("--timestamps", choices=("software", "hardware"), default="software",
                   help="SocketCAN receive timestamps: kernel software (SO_TIMESTAMPNS) or the "
                   "driver's raw hardware stamps where it gives them")
    r.add_argument("--drain-s", type=float, default=5.0,
                   help="on SIGTERM/SIGINT read the socket until it is empty, for at most S "
                   "seconds, before closing the file (default %(default)s)")
    r.add_argument("--rcvbuf-mib", type=float, default=32.0,
                   help="socket receive buffer to ask for, MiB (SO_RCVBUFFORCE where "
                   "permitted, else SO_RCVBUF; the granted size is logged and recorded; "
                   "default %(default)s)")
    r.add_argument("--priority", type=int,
                   help="SCHED_FIFO priority (default: 10 below the lowest realtime.priority "
                   "of the --config files, else 70: under the control loops, above ordinary "
                   "processes)")
    r.add_argument("--no-rt", action="store_true",
                   help="keep the normal scheduling policy (the recorder may then be starved "
                   "by SCHED_FIFO loops; losses are counted)")
    r.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    r.add_argument("--live", type=int, nargs="?", const=8765, metavar="PORT",
                   help="also serve every channel over the Foxglove WebSocket protocol on PORT "
                   "(default 8765; needs otsm-rt[live]); a slow or absent client loses live "
                   "messages (counted), never recorded ones")
    r.add_argument("--live-host", default="127.0.0.1",
                   help="address the live view binds to (default %(default)s: this host only)")
    r.add_argument("--self-test-rate", type=float, help=argparse.SUPPRESS)
    r.add_argument("--self-test-count", type=int, help=argparse.SUPPRESS)
    r.set_defaults(func=cmd_record)

    rp = sub.add_parser("report", help="latency, jitter, missed periods, rejects, bus load")
    rp.add_argument("trace")
    rp.add_argument("--json", action="store_true", help="one JSON object on stdout")
    rp.add_argument("--plot", metavar="DIR", help="write PNG histograms and a latency plot")
    rp.add_argument("--bitrate", type=float, default=1_000_000,
                    help="bus bitrate for the load figure (default 1 Mbit/s)")
    common(rp)
    rp.set_defaults(func=cmd_report)

    pl = sub.add_parser("plot", help="phase portrait and time series of a run")
    pl.add_argument("trace")
    pl.add_argument("--out", required=True, metavar="DIR")
    pl.add_argument("--node", type=int, help="axis (default: the first with Encoder frames)")
    pl.add_argument("--alpha", type=float, help="switching curve alpha (default: recorded "
                    "controller config, else 0.6)")
    pl.add_argument("--zoom", type=float, help="half-width of the zoom window in x1")
    pl.add_argument("--config", metavar="FILE", help="controller YAML to follow the set point "
                    "with (default: the one recorded in the trace; a python-can log has none, "
                    "so the shipped defaults)")
    common(pl)
    pl.set_defaults(func=cmd_plot)

    rl = sub.add_parser("replay", help="send recorded frames with their original timing")
    rl.add_argument("trace")
    rl.add_argument("--channel")
    rl.add_argument("--interface")
    rl.add_argument("--speed", type=float, default=1.0, help="time scale (2 = twice as fast)")
    rl.add_argument("--ids", help="only these ids, e.g. 0x002,0x003")
    rl.add_argument("--loop", type=int, default=1, help="play the trace N times")
    rl.add_argument("--json", action="store_true")
    common(rl)
    rl.set_defaults(func=cmd_replay)

    i = sub.add_parser("info", help="channels, counts, duration, metadata")
    i.add_argument("trace")
    i.add_argument("--json", action="store_true")
    common(i)
    i.set_defaults(func=cmd_info)

    rc = sub.add_parser("recover", help="rewrite a file a killed recorder left as a "
                        "complete, indexed MCAP")
    rc.add_argument("trace", help="the truncated MCAP file")
    rc.add_argument("out", help="the MCAP file to write (not the input)")
    rc.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd")
    common(rc)
    rc.set_defaults(func=cmd_recover)

    e = sub.add_parser("export", help="python-can csv, candump log, or csv with verdicts")
    e.add_argument("trace")
    e.add_argument("--format", choices=("csv", "candump", "csv-verdict"), required=True,
                   help="csv: python-can's CSV (can.CSVReader reads it); candump: can-utils "
                   "log (candump -L); csv-verdict: raw frames with node, type, counter and the "
                   "receive gate's verdict, or with --topic one decoded topic's fields")
    e.add_argument("--out", help="output file (default stdout)")
    e.add_argument("--topic", help="csv-verdict of one decoded topic (e.g. /axis0/encoder) instead of "
                   "raw frames")
    e.add_argument("--channel-name", help="channel in candump lines (default: the recorded one)")
    common(e)
    e.set_defaults(func=cmd_export)

    cv = sub.add_parser("convert", help="MCAP <-> python-can log formats (.log .asc .blf "
                        ".trc .csv), by suffix")
    cv.add_argument("trace", help="input: MCAP or a python-can log")
    cv.add_argument("out", help="output: .mcap or a python-can log suffix (.gz allowed)")
    cv.add_argument("--config", action="append", metavar="FILE",
                    help="controller/plant/scenario YAML for the derived fields when writing "
                    "MCAP from a log (a log holds no configs; default: the shipped defaults)")
    common(cv)
    cv.set_defaults(func=cmd_convert)

    from otsm_tools.trace.dbc import add_parser as add_dbc_parser

    add_dbc_parser(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except TraceError as exc:
        _err(str(exc))
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
