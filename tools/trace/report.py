"""``otsm-trace report``: reaction latency, encoder period jitter, missed periods, rejects, bus load.

Everything is recomputed from ``/can/raw`` (every frame as received, with its kernel receive
time) through the same gate the controller uses (:class:`otsm_tools.trace.frames.Gate`), so a
report does not depend on what the recorder derived, and works on any trace with raw frames.

Definitions
    reaction latency   for each ForceCommand: its receive time minus that of the latest Encoder
                       frame of the same axis whose counter the command ``answers``, received
                       before the command. Each Encoder frame is paired once (its first answer):
                       the controller's timed safe commands re-send an old ``answers`` value and
                       are counted as ``repeated_answer``, not as a reaction. Frames a receiver
                       drops for their sequence (a repeated counter) take no part in pairing:
                       the controller answered the original.
    encoder period     inter-arrival time of consecutive Encoder frames of one axis.
    rejected frames    what a receiver drops, by reason: the codec's stateless checks and the
                       alive-counter sequence (REPEATED, WRONG_SEQUENCE). Timing analysis uses
                       every frame the codec decodes, sequence rejects included (they were
                       on the bus at that time).
    missed periods     per gap longer than 1.5 nominal periods: round(gap / period) - 1. The
                       nominal period comes from the recorded controller config, else the
                       median inter-arrival time. Counter gaps are reported separately
                       (``encoder_gaps``): a late frame is a timing gap, a lost frame both.
    recorder losses    frames the recorder itself lost (``/recorder/loss``, see
                       :mod:`otsm_tools.trace.integrity`). A gap that spans such a loss is
                       the recorder's, not the wire's: the sequence check restarts after it
                       (no WRONG_SEQUENCE/REPEATED for it) and the encoder interval across it
                       is counted in ``recorder_gaps``, not as missed periods or jitter. The
                       header says ``incomplete`` whenever the recorder did.
    per axis           every figure also per axis (``axes``); ``reaction_latency_us`` pools
                       all axes, ``reaction_latency_worst_axis`` names the axis owning the
                       largest latency and gives its own distribution.
    percentiles        linear interpolation between ranks (numpy's default, the same as
                       :func:`otsm_rt.stats.percentile_sorted`), in microseconds.
    bus load           exact bits of each classic frame incl. stuff bits, EOF and intermission
                       (:mod:`otsm_tools.trace.busload`), over the trace's duration, as % of
                       ``bitrate`` (default 1 Mbit/s); ``peak_percent`` over 100 ms windows.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from otsm_rt import codec
from otsm_rt.codec import MsgType
from otsm_tools.trace.frames import Gate, message_from_raw, recorded_sections
from otsm_tools.trace.integrity import TOPIC_LOSS
from otsm_tools.trace.reference import ReferenceFollower
from otsm_tools.trace.schemas import TOPIC_RAW, TOPIC_SUFFIX, enum_name
from otsm_tools.trace.source import NO_METADATA_NOTE, open_trace, trace_recording_state

QUANTILES = (("p50", 50.0), ("p90", 90.0), ("p99", 99.0), ("p999", 99.9))
DEFAULT_BITRATE = 1_000_000
NS = 1_000_000_000


def summarize(values_us: Sequence[float] | np.ndarray) -> dict[str, float | int | None]:
    """``{p50, p90, p99, p999, max, min, mean, count}`` of samples in microseconds."""
    a = np.asarray(values_us, dtype=np.float64)
    out: dict[str, float | int | None] = {}
    if a.size == 0:
        out.update({k: None for k, _ in QUANTILES})
        out.update(max=None, min=None, mean=None, count=0)
        return out
    qs = np.percentile(a, [q for _, q in QUANTILES])
    for (k, _), v in zip(QUANTILES, qs, strict=True):
        out[k] = round(float(v), 3)
    out["max"] = round(float(a.max()), 3)
    out["min"] = round(float(a.min()), 3)
    out["mean"] = round(float(a.mean()), 3)
    out["count"] = int(a.size)
    return out


class _Axis:
    """Per-axis accumulation while streaming the trace."""

    def __init__(self, node: int) -> None:
        self.node = node
        self.pairing = ReferenceFollower()  # only its pairing rule is used here
        self.enc_times: list[int] = []
        self.enc_counters: list[int] = []
        self.enc_after_loss: list[bool] = []  # a recorder loss lies before this frame
        self.after_loss = False
        self.lat_t: list[int] = []
        self.lat_us: list[float] = []
        self.commands = 0
        self.safe_commands = 0
        self.fault_commands = 0
        self.unanswered = 0  # no Encoder frame with that counter before it
        self.repeated_answer = 0  # that Encoder frame was answered already
        self.status: dict[str, Any] = {}
        self.rejects: dict[str, int] = {}
        self.estatus: dict[str, Any] = {}
        self.efaults: dict[str, int] = {}
        self.latency_reported_max = 0
        self.lateness_reported_max = 0
        self.state_changes: list[tuple[float, str]] = []


def _nominal_periods(metadata: dict[str, dict[str, str]]) -> dict[int, float]:
    """Encoder period per axis (s) from the recorded configs: the plant's, else the controller's."""
    out: dict[int, float] = {}
    ctrl: dict[int, float] = {}
    for k, d, _ in recorded_sections(metadata):
        node = (d.get("axis") or {}).get("node_id", 0)
        pu = d.get("period_us")
        if isinstance(pu, int | float) and pu > 0:
            (out if k == "plant" else ctrl).setdefault(int(node), pu * 1e-6)
    for n, p in ctrl.items():
        out.setdefault(n, p)
    return out


def report_dict(
    path: str | Path,
    *,
    bitrate: float = DEFAULT_BITRATE,
    progress: bool | None = None,
    keep_series: bool = False,
    warn: Any = None,
) -> dict[str, Any]:
    """The full report of one trace as a JSON-able dict (see the module docstring).

    With ``keep_series`` the dict also holds ``_series`` (numpy arrays for the plots); it is
    stripped by :func:`to_json`.
    """
    reader = open_trace(path, progress=progress, warn=warn)
    gate = Gate()
    judge = gate.judge
    axes: dict[int, _Axis] = {}
    frames: dict[str, int] = {"total": 0, "decoded": 0, "rejected": 0, "error": 0,
                              "remote": 0, "extended": 0, "fd": 0}
    by_type: dict[str, int] = {}
    by_id: dict[int, int] = {}  # every frame as received, by arbitration id
    rejected: dict[str, int] = {}
    # bus-load columns (classic frames only)
    bl_t: list[int] = []
    bl_id: list[int] = []
    bl_ext: list[bool] = []
    bl_rtr: list[bool] = []
    bl_dlc: list[int] = []
    bl_data = bytearray()
    t_first: int | None = None
    t_last: int | None = None
    pad = bytes(8)
    losses: list[dict[str, Any]] = []
    loads = json.loads
    for m in reader.messages((TOPIC_RAW, TOPIC_LOSS)):
        t_ns = m.log_time
        if m.topic == TOPIC_LOSS:
            # the recorder lost frames here: whatever the next frames' counters and times say
            # about the gap is the recorder's hole, not the bus
            d = loads(m.data)
            losses.append({"t_ns": t_ns, "kind": d.get("kind"), "lost": int(d.get("lost", 0))})
            for v in gate.validators.values():
                v.reset_sequence()
            for ax in axes.values():
                ax.after_loss = True
            continue
        msg = message_from_raw(loads(m.data), t_ns)
        frames["total"] += 1
        if t_first is None:
            t_first = t_ns
        t_last = t_ns
        if msg.is_error_frame:
            frames["error"] += 1
        elif msg.is_fd:
            frames["fd"] += 1
        else:
            bl_t.append(t_ns)
            bl_id.append(msg.arbitration_id)
            bl_ext.append(msg.is_extended_id)
            bl_rtr.append(msg.is_remote_frame)
            bl_dlc.append(msg.dlc)
            bl_data += (bytes(msg.data) + pad)[:8]
        if msg.is_remote_frame:
            frames["remote"] += 1
        if msg.is_extended_id:
            frames["extended"] += 1
        aid = msg.arbitration_id
        by_id[aid] = by_id.get(aid, 0) + 1
        frame, reason, _detail, _stage = judge(msg)
        if reason is not None:
            frames["rejected"] += 1
            rejected[reason.name] = rejected.get(reason.name, 0) + 1
            if frame is None:
                continue
            # a sequence reject (repeated/out-of-order counter) was on the bus: it still
            # counts for the timing analysis below, a receiver just would not apply it
        frames["decoded"] += 1
        node = msg.arbitration_id >> 5
        ax = axes.get(node)
        if ax is None:
            ax = axes[node] = _Axis(node)
        mt = frame.msg_type
        tname = TOPIC_SUFFIX[mt]
        by_type[tname] = by_type.get(tname, 0) + 1
        accepted = reason is None
        if mt == MsgType.ENCODER:
            c = frame.counter
            ax.enc_times.append(t_ns)
            ax.enc_counters.append(c)
            ax.enc_after_loss.append(ax.after_loss)
            ax.after_loss = False
            if accepted:  # a receiver drops a sequence reject: nothing can answer it
                ax.pairing.encoder(c, t_ns)
        elif mt == MsgType.FORCE_COMMAND:
            ax.commands += 1
            if frame.safe:
                ax.safe_commands += 1
            if frame.fault:
                ax.fault_commands += 1
            te, how = ax.pairing.pair(frame.answers, t_ns, accepted)
            if te is not None:
                ax.lat_t.append(t_ns)
                ax.lat_us.append((t_ns - te) / 1000.0)
            elif how == "unanswered":
                ax.unanswered += 1
            else:
                ax.repeated_answer += 1
        elif mt == MsgType.CONTROLLER_STATUS:
            st = {"state": enum_name(codec.State, int(frame.state)),
                  "faults": enum_name(codec.Fault, int(frame.faults)) or "none",
                  "regime": _regime_name(int(frame.regime)), "safe": bool(frame.safe),
                  "rejected_total": int(frame.rejected_total),
                  "latency_us": int(frame.latency_us)}
            if st["state"] != ax.status.get("state"):
                ax.state_changes.append(((t_ns - (t_first or t_ns)) / NS,
                                         f"controller {st['state']}"))
            ax.status = st
            ax.latency_reported_max = max(ax.latency_reported_max, int(frame.latency_us))
        elif mt == MsgType.CONTROLLER_REJECTS:
            ax.rejects[enum_name(codec.Reject, int(frame.reason))] = int(frame.count)
        elif mt == MsgType.EMULATOR_STATUS:
            es = {"state": enum_name(codec.EmuState, int(frame.state)),
                  "flags": enum_name(_emuflag(), int(frame.flags)) or "none",
                  "missed_periods": int(frame.missed_periods),
                  "lateness_max_us": int(frame.lateness_max_us)}
            if es["state"] != ax.estatus.get("state"):
                ax.state_changes.append(((t_ns - (t_first or t_ns)) / NS,
                                         f"emulator {es['state']}"))
            ax.estatus = es
            ax.lateness_reported_max = max(ax.lateness_reported_max, int(frame.lateness_max_us))
        elif mt == MsgType.EMULATOR_FAULTS:
            ax.efaults[enum_name(codec.FaultKind, int(frame.kind))] = int(frame.count)

    status = reader.status
    nominal = _nominal_periods(reader.metadata)
    # ---- per-axis analysis
    all_lat: list[np.ndarray] = []
    all_lat_t: list[np.ndarray] = []
    all_per: list[np.ndarray] = []
    missed_total = 0
    gaps_total = {"timing_gaps": 0, "counter_gaps": 0, "lost_by_counter": 0, "repeated": 0}
    axes_out: dict[str, Any] = {}
    commands = {"total": 0, "paired": 0, "safe": 0, "fault": 0, "unanswered": 0,
                "repeated_answer": 0}
    series: dict[str, Any] = {}
    recorder_gaps_total = 0
    for node, ax in sorted(axes.items()):
        et = np.asarray(ax.enc_times, dtype=np.int64)
        per_us = np.diff(et) / 1000.0 if et.size > 1 else np.zeros(0)
        # intervals spanning a recorder loss are holes in the trace, not bus timing
        wire = ~np.asarray(ax.enc_after_loss[1:], dtype=bool) if et.size > 1 else \
            np.zeros(0, dtype=bool)
        rgaps = int(np.count_nonzero(~wire))
        recorder_gaps_total += rgaps
        per_us = per_us[wire]
        period_s = nominal.get(node)
        period_src = "config"
        if period_s is None and per_us.size:
            period_s = float(np.median(per_us)) * 1e-6
            period_src = "median inter-arrival"
        missed = 0
        tgaps = 0
        if period_s and per_us.size:
            p_us = period_s * 1e6
            big = per_us[per_us > 1.5 * p_us]
            tgaps = int(big.size)
            missed = int(np.sum(np.maximum(np.rint(big / p_us) - 1, 1))) if big.size else 0
        cg = lost = rep = 0
        if len(ax.enc_counters) > 1:
            d = (np.diff(np.asarray(ax.enc_counters, dtype=np.int64)) % 16)[wire]
            cg = int(np.count_nonzero(d > 1))
            lost = int(np.sum(d[d > 1] - 1))
            rep = int(np.count_nonzero(d == 0))
        lat = np.asarray(ax.lat_us)
        missed_total += missed
        gaps_total["timing_gaps"] += tgaps
        gaps_total["counter_gaps"] += cg
        gaps_total["lost_by_counter"] += lost
        gaps_total["repeated"] += rep
        for k, v in (("total", ax.commands), ("paired", len(ax.lat_us)),
                     ("safe", ax.safe_commands), ("fault", ax.fault_commands),
                     ("unanswered", ax.unanswered), ("repeated_answer", ax.repeated_answer)):
            commands[k] += v
        all_lat.append(lat)
        all_lat_t.append(np.asarray(ax.lat_t, dtype=np.int64))
        all_per.append(per_us)
        axes_out[str(node)] = {
            "reaction_latency_us": summarize(lat),
            "encoder_period_us": summarize(per_us),
            "nominal_period_us": round(period_s * 1e6, 3) if period_s else None,
            "nominal_period_source": period_src if period_s else None,
            "missed_periods": missed,
            "encoder_gaps": {"timing_gaps": tgaps, "counter_gaps": cg, "lost_by_counter": lost,
                             "repeated": rep},
            "recorder_gaps": rgaps,
            "encoder_frames": int(et.size),
            "commands": {"total": ax.commands, "paired": len(ax.lat_us),
                         "safe": ax.safe_commands, "fault": ax.fault_commands,
                         "unanswered": ax.unanswered, "repeated_answer": ax.repeated_answer},
            "controller_reported": {
                "last_status": ax.status or None,
                "latency_us_max": ax.latency_reported_max if ax.status else None,
                "rejects": dict(sorted(ax.rejects.items())),
            },
            "emulator_reported": {
                "last_status": ax.estatus or None,
                "lateness_max_us": ax.lateness_reported_max if ax.estatus else None,
                "missed_periods": ax.estatus.get("missed_periods") if ax.estatus else None,
                "faults_injected": dict(sorted(ax.efaults.items())),
            },
            "state_changes": [{"t_s": round(t, 6), "what": w} for t, w in ax.state_changes],
        }
        if keep_series:
            series[str(node)] = {"lat_t_ns": np.asarray(ax.lat_t, dtype=np.int64), "lat_us": lat,
                                 "enc_t_ns": et, "period_us": per_us}
    lat_all = np.concatenate(all_lat) if all_lat else np.zeros(0)
    per_all = np.concatenate(all_per) if all_per else np.zeros(0)
    worst = max(((a["reaction_latency_us"]["max"], n) for n, a in axes_out.items()
                 if a["reaction_latency_us"]["count"]), default=None)
    rec_state = trace_recording_state(reader)

    # ---- bus load
    from otsm_tools.trace.busload import bus_load, frame_bits

    if bl_t:
        bits = frame_bits(np.asarray(bl_id), np.asarray(bl_ext), np.asarray(bl_rtr),
                          np.asarray(bl_dlc), np.frombuffer(bytes(bl_data), dtype=np.uint8))
        t_rel = (np.asarray(bl_t, dtype=np.int64) - bl_t[0]) / NS
        load = bus_load(t_rel, bits, bitrate)
    else:
        load = bus_load(np.zeros(0), np.zeros(0), bitrate)
    load = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in load.items()}
    load["excluded"] = {"error_frames": frames["error"], "fd_frames": frames["fd"]}

    frames_out = dict(frames)
    frames_out["by_type"] = dict(sorted(by_type.items()))
    frames_out["lost_by_sequence"] = gate.lost_frames
    frames_out["by_id"] = {f"0x{k:03X}": v for k, v in sorted(by_id.items())}
    out: dict[str, Any] = {
        "file": {
            "path": str(path),
            "format": getattr(reader, "format", "") or "mcap",
            "note": NO_METADATA_NOTE if getattr(reader, "is_log", False) else "",
            "complete": status.complete,
            "truncated": status.truncated,
            "detail": status.detail,
            "bytes_read": status.good_bytes,
            "bytes": status.file_bytes,
            "chunks": status.chunks,
        },
        "recorder": {
            "complete": rec_state.complete,
            "state": rec_state.label(),
            "lost": rec_state.lost,
            "losses": len(losses),
            "lost_marked": sum(x["lost"] for x in losses),
            "first_loss_s": round((losses[0]["t_ns"] - (t_first or losses[0]["t_ns"])) / NS, 6)
            if losses else None,
            "recorder_gaps": recorder_gaps_total,
        },
        "duration_s": round((t_last - t_first) / NS, 6) if t_first is not None and t_last else 0.0,
        "reaction_latency_us": summarize(lat_all),
        "reaction_latency_worst_axis": None if worst is None else {
            "axis": worst[1], **axes_out[worst[1]]["reaction_latency_us"]},
        "encoder_period_us": summarize(per_all),
        "missed_periods": missed_total,
        "encoder_gaps": gaps_total,
        "rejected_frames": dict(sorted(rejected.items())),
        "commands": commands,
        "bus_load": load,
        "frames": frames_out,
        "axes": axes_out,
        "recording": reader.metadata.get("recording_end"),
        "scenario": reader.metadata.get("scenario"),
    }
    if keep_series:
        out["_series"] = series
    return out


def _regime_name(v: int) -> str:
    try:
        from otsm_rt.regime import Regime

        return enum_name(Regime, v)
    except ImportError:  # pragma: no cover
        return str(v)


def _emuflag() -> Any:
    return getattr(codec, "EmuFlag", codec.Fault)


def to_json(rep: dict[str, Any]) -> str:
    clean = {k: v for k, v in rep.items() if not k.startswith("_")}
    return json.dumps(clean, indent=2, sort_keys=False, default=_json_default)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        return f"{v:.1f}"
    return str(v)


def format_text(rep: dict[str, Any]) -> str:
    """The human-readable report."""
    lines = []
    f = rep["file"]
    state = "complete" if f["complete"] else f"TRUNCATED ({f['detail']})"
    rs = rep["recorder"]
    lines.append(f"trace {f['path']}: {state}, {rep['duration_s']:.3f} s, "
                 f"{rep['frames']['total']} frames; recording {rs['state']}")
    if rs["losses"] or rs["recorder_gaps"]:
        lines.append(f"recorder losses: {rs['lost_marked']} frames in {rs['losses']} losses "
                     f"(first at {rs['first_loss_s']} s), {rs['recorder_gaps']} encoder gaps "
                     "span them: the recorder's holes, not counted as bus faults below")
    if f.get("note"):
        lines.append(f"{f['format']} log: {f['note']}")
    if rep.get("scenario"):
        lines.append(f"scenario: {rep['scenario'].get('name')}")
    head = f"{'':28s}{'count':>9s}{'p50':>10s}{'p90':>10s}{'p99':>10s}{'p99.9':>10s}{'max':>10s}"

    def row(label: str, s: dict[str, Any]) -> str:
        return (f"{label:28s}{s['count']:>9d}{_fmt(s['p50']):>10s}{_fmt(s['p90']):>10s}"
                f"{_fmt(s['p99']):>10s}{_fmt(s['p999']):>10s}{_fmt(s['max']):>10s}")

    lines.append(head)
    worst = rep.get("reaction_latency_worst_axis")
    if len(rep["axes"]) > 1 and worst:
        lines.append(row(f"reaction latency [us] axis{worst['axis']} (worst)", worst))
        lines.append(row("  all axes pooled", rep["reaction_latency_us"]))
    else:
        lines.append(row("reaction latency [us]", rep["reaction_latency_us"]))
    lines.append(row("encoder period [us]", rep["encoder_period_us"]))
    if len(rep["axes"]) > 1:
        for n, a in rep["axes"].items():
            lines.append(row(f"  axis{n} latency [us]", a["reaction_latency_us"]))
            lines.append(row(f"  axis{n} period [us]", a["encoder_period_us"]))
    g = rep["encoder_gaps"]
    lines.append(f"missed periods: {rep['missed_periods']} (timing gaps {g['timing_gaps']}, "
                 f"counter gaps {g['counter_gaps']} = {g['lost_by_counter']} frames lost, "
                 f"repeated counters {g['repeated']})")
    c = rep["commands"]
    lines.append(f"commands: {c['total']} ({c['paired']} paired with their encoder frame, "
                 f"{c['safe']} safe, {c['fault']} with fault flag, {c['unanswered']} unanswered, "
                 f"{c['repeated_answer']} repeated answers)")
    rj = rep["rejected_frames"]
    lines.append("rejected frames: " + (", ".join(f"{k} {v}" for k, v in rj.items()) or "none"))
    b = rep["bus_load"]
    lines.append(f"bus load: {b['percent']:.2f} % of {b['bitrate'] / 1e6:g} Mbit/s "
                 f"({b['bits_per_s'] / 1e3:.1f} kbit/s, peak {b['peak_percent']:.2f} % per "
                 f"{b['peak_window_s'] * 1e3:.0f} ms, {b['mean_bits_per_frame']:.1f} bits/frame "
                 f"incl. stuffing)")
    fr = rep["frames"]
    lines.append("frames: " + ", ".join(f"{k} {v}" for k, v in fr["by_type"].items())
                 + f"; rejected {fr['rejected']}, error {fr['error']}")
    for n, a in rep["axes"].items():
        cr, er = a["controller_reported"], a["emulator_reported"]
        if cr["last_status"]:
            s = cr["last_status"]
            lines.append(f"axis{n} controller reports: state {s['state']}, faults {s['faults']}, "
                         f"regime {s['regime']}, rejected_total {s['rejected_total']}, "
                         f"latency max {cr['latency_us_max']} us"
                         + (f", rejects {cr['rejects']}" if any(cr["rejects"].values()) else ""))
        if er["last_status"]:
            s = er["last_status"]
            lines.append(f"axis{n} emulator reports: state {s['state']}, flags {s['flags']}, "
                         f"missed periods {s['missed_periods']}, lateness max "
                         f"{er['lateness_max_us']} us"
                         + (f", faults injected {er['faults_injected']}"
                            if any(er["faults_injected"].values()) else ""))
    rec = rep.get("recording")
    if rec:
        lines.append(f"recorder: {rec.get('frames')} frames, dropped queue "
                     f"{rec.get('dropped_queue')} kernel {rec.get('dropped_kernel')}, stopped by "
                     f"{rec.get('stop_reason')}"
                     + (f", drained {rec['drained']} at stop ({rec.get('drain_end')})"
                        if "drained" in rec else ""))
    elif not f["complete"]:
        lines.append("recorder: no end record (the recorder did not finish the file)")
    return "\n".join(lines)
