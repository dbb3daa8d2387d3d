"""``otsm-vcan``: check, bring up and take down a native SocketCAN vcan interface.

Why: the bench, the vcan tests and ``tools/run-tests`` must decide whether this machine's own
kernel can carry CAN frames (then everything runs natively) or whether they need the
user-mode-Linux guest (``tools/uml_run.py``). ``vcan_reason`` answers that with the reason a
person can act on; ``up`` does the three commands a bench host needs, or prints them for sudo.

    otsm-vcan check [--channel vcan0]     exit 0 when a CAN_RAW socket binds to the channel
    otsm-vcan up [--channel vcan0 ...]    modprobe vcan; ip link add ... type vcan; ip link set up
    otsm-vcan down [--channel vcan0 ...]  ip link delete
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
import shutil
import socket
import subprocess
import sys
from collections.abc import Sequence

DEFAULT_CHANNEL = "vcan0"
ARPHRD_CAN = 280
IFF_UP = 0x1
_SYSTEM_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
_CHANNEL = re.compile(r"^[A-Za-z0-9_.-]{1,15}$")
_MODULES = ("can", "can_raw", "can_bcm", "vcan")


def vcan_reason(channel: str = DEFAULT_CHANNEL) -> str | None:
    """None when a CAN_RAW socket binds to *channel* and the link is up, else why not."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no AF_CAN support"
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return (
            f"the kernel has no SocketCAN ({exc.strerror or exc}); run CAN programs in the UML "
            "guest: python3 tools/uml_run.py -- CMD"
        )
    try:
        sock.bind((channel,))
    except OSError as exc:
        return (
            f"cannot bind a CAN_RAW socket to {channel} ({exc.strerror or exc}); "
            f"bring it up with: otsm-vcan up --channel {channel}"
        )
    finally:
        sock.close()
    flags = _read_sys(channel, "flags")
    if flags is not None and not int(flags, 16) & IFF_UP:
        return f"{channel} exists but is down; run: ip link set up {channel}"
    return None


def kernel_has_can() -> bool:
    """True when this kernel has SocketCAN at all (a CAN_RAW socket can be created)."""
    if not hasattr(socket, "AF_CAN"):
        return False
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError:
        return False
    return True


def has_vcan(channel: str = DEFAULT_CHANNEL) -> bool:
    """True when SocketCAN works natively on *channel* (no UML guest needed)."""
    return vcan_reason(channel) is None


def _read_sys(channel: str, attr: str) -> str | None:
    try:
        with open(f"/sys/class/net/{channel}/{attr}") as fh:
            return fh.read().strip()
    except OSError:
        return None


def _tool(name: str) -> str:
    path = shutil.which(name, path=_SYSTEM_PATH + ":" + os.environ.get("PATH", ""))
    if path is None:
        pkg = {"ip": "iproute2", "modprobe": "kmod"}[name]
        raise SystemExit(f"otsm-vcan: {name} not found: apt-get install {pkg}")
    return path


def _commands_up(channel: str) -> list[list[str]]:
    cmds: list[list[str]] = []
    if _read_sys(channel, "type") is None:
        cmds.append(["ip", "link", "add", "dev", channel, "type", "vcan"])
    cmds.append(["ip", "link", "set", "up", channel])
    return cmds


def _run(argv: list[str]) -> tuple[int, str]:
    tool = _tool(argv[0])
    proc = subprocess.run([tool, *argv[1:]], capture_output=True, text=True, check=False)
    return proc.returncode, (proc.stderr or proc.stdout).strip()


def cmd_check(channels: Sequence[str]) -> int:
    """Exit 0 when every channel binds; print the reason otherwise."""
    rc = 0
    for ch in channels:
        reason = vcan_reason(ch)
        if reason is None:
            print(f"{ch}: ok (SocketCAN CAN_RAW socket binds, link up)")
        else:
            print(f"{ch}: not usable: {reason}", file=sys.stderr)
            rc = 1
    return rc


def cmd_up(channels: Sequence[str]) -> int:
    """modprobe + ip link add/up; as non-root, print the exact sudo commands instead."""
    todo = [ch for ch in channels if vcan_reason(ch) is not None]
    if not todo:
        print(f"{', '.join(channels)}: already up")
        return 0
    modprobe = ["modprobe", "-a", *_MODULES]
    if os.geteuid() != 0:
        print("otsm-vcan: bringing up vcan needs root; run:", file=sys.stderr)
        lines = [modprobe] + [c for ch in todo for c in _commands_up(ch)]
        for argv in lines:
            print("  sudo " + shlex.join(argv), file=sys.stderr)
        return 1
    if not os.path.isdir("/sys/module/vcan"):
        rc, err = _run(modprobe)
        if rc != 0 and not os.path.isdir("/sys/module/vcan"):
            print(
                f"otsm-vcan: cannot load the CAN modules ({err}); this kernel has no vcan. "
                "Run CAN programs in the UML guest instead: python3 tools/uml_run.py -- CMD",
                file=sys.stderr,
            )
            return 1
    for ch in todo:
        for argv in _commands_up(ch):
            rc, err = _run(argv)
            if rc != 0:
                print(f"otsm-vcan: {shlex.join(argv)} failed: {err}", file=sys.stderr)
                return 1
        reason = vcan_reason(ch)
        if reason is not None:
            print(f"otsm-vcan: {ch} still not usable: {reason}", file=sys.stderr)
            return 1
        print(f"{ch}: up")
    return 0


def cmd_down(channels: Sequence[str]) -> int:
    """ip link delete each vcan channel that exists (never a non-CAN interface)."""
    rc = 0
    for ch in channels:
        kind = _read_sys(ch, "type")
        if kind is None:
            print(f"{ch}: not present")
            continue
        if kind != str(ARPHRD_CAN):
            print(f"otsm-vcan: {ch} is not a CAN interface; left alone", file=sys.stderr)
            rc = 1
            continue
        argv = ["ip", "link", "delete", "dev", ch]
        if os.geteuid() != 0:
            print(f"otsm-vcan: needs root; run:\n  sudo {shlex.join(argv)}", file=sys.stderr)
            rc = 1
            continue
        code, err = _run(argv)
        if code != 0:
            print(f"otsm-vcan: {shlex.join(argv)} failed: {err}", file=sys.stderr)
            rc = 1
        else:
            print(f"{ch}: deleted")
    return rc


def _channel(value: str) -> str:
    if not _CHANNEL.match(value):
        raise argparse.ArgumentTypeError(f"{value!r} is not a valid interface name")
    return value


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="otsm-vcan", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    for name, help_ in (
        ("check", "exit 0 when a CAN_RAW socket binds to the channel"),
        ("up", "load vcan and bring the channel(s) up (prints sudo commands when not root)"),
        ("down", "delete the vcan channel(s)"),
    ):
        sp = sub.add_parser(name, help=help_)
        sp.add_argument(
            "--channel",
            action="append",
            type=_channel,
            metavar="NAME",
            help=f"interface (repeatable; default {DEFAULT_CHANNEL})",
        )
    args = p.parse_args(argv)
    channels = args.channel or [DEFAULT_CHANNEL]
    return {"check": cmd_check, "up": cmd_up, "down": cmd_down}[args.cmd](channels)


if __name__ == "__main__":
    sys.exit(main())
