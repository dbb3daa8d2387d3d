"""The shipped Foxglove layout (``config/foxglove-layout.json``), built with ``foxglove.layouts``.

Panels for one axis: the phase portrait x1-x2 (the sliding variable's plane, as ``otsm-trace
plot`` draws it), x1, u (the commanded force) and xi over time, the reaction latency per command,
the controller's state and the ``/log`` lines. The topics and fields are the recorder's
(:mod:`otsm_tools.trace.schemas`), so the same layout serves a live ``record --live`` and a
recorded MCAP. Regenerate with ``python -m otsm_tools.trace.layout > config/foxglove-layout.json``
(a test checks that the shipped file is what this module builds).
"""

from __future__ import annotations

import json
import sys
from typing import Any

from otsm_rt.codec import MsgType
from otsm_tools.trace.schemas import TOPIC_LOG, decoded_topic


def series(node: int = 0) -> dict[str, list[tuple[MsgType, str, str]]]:
    """Panel title -> (message type, field, label) of every plotted series (x axis first for
    the phase portrait)."""
    return {
        "phase portrait x1-x2": [(MsgType.ENCODER, "x1", "x1 [m]"),
                                 (MsgType.ENCODER, "x2", "x2 [m/s]")],
        "x1, u, xi over time": [(MsgType.ENCODER, "x1", "x1 [m]"),
                                (MsgType.FORCE_COMMAND, "force", "u [N]"),
                                (MsgType.EMULATOR_DEBUG, "xi", "xi")],
        "reaction latency [us]": [(MsgType.FORCE_COMMAND, "latency_us", "latency [us]")],
        "controller: reported latency, state": [
            (MsgType.CONTROLLER_STATUS, "latency_us", "reported latency [us]"),
            (MsgType.CONTROLLER_STATUS, "state", "state")],
    }


def build(node: int = 0) -> Any:
    """The layout as a ``foxglove.layouts.Layout``."""
    import foxglove.layouts as fl

    def path(mt: MsgType, fieldname: str) -> str:
        return f"{decoded_topic(node, mt)}.{fieldname}"

    panels = []
    for title, items in series(node).items():
        if title.startswith("phase"):
            (mx, fx, _), (my, fy, label) = items
            cfg = fl.PlotConfig(x_axis_val="custom", x_axis_path=fl.PlotXAxisPath(
                value=path(mx, fx), enabled=True), x_axis_label="x1 [m]",
                paths=[fl.PlotSeries(value=path(my, fy), label=label, enabled=True,
                                     show_line=False)])
        else:
            cfg = fl.PlotConfig(x_axis_val="timestamp", paths=[
                fl.PlotSeries(value=path(mt, f), label=label, enabled=True,
                              timestamp_method="receiveTime") for mt, f, label in items])
        panels.append(fl.PlotPanel(title=title, config=cfg))
    left = fl.SplitContainer(direction="column", items=[fl.SplitItem(content=panels[0])])
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(content=p) for p in panels[1:]] + [
        fl.SplitItem(content=fl.RawMessagesPanel(
            title="log", config=fl.RawMessagesConfig(topic_path=TOPIC_LOG)))])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=1, content=left), fl.SplitItem(proportion=1, content=right)]))


def layout_text(node: int = 0) -> str:
    """The layout file's text: indented JSON, newline-terminated."""
    return json.dumps(json.loads(build(node).to_json()), indent=2) + "\n"


if __name__ == "__main__":
    sys.stdout.write(layout_text(int(sys.argv[1]) if len(sys.argv) > 1 else 0))
