"""``otsm-install-units``: install the systemd units, bench network files and an example config.

Why a tool rather than "copy systemd/*": the units name the virtualenv in ``ExecStart=``
(``/opt/otsm/venv`` by default) and the config they read must exist before the first start; this
does both, never overwrites an existing config, and ``--dry-run`` shows every step first.
``--axes N`` sets up N axes on one bus: ``axis0.yaml`` .. ``axis<N-1>.yaml`` with node ids
0..N-1, one ``otsm-controller@axisK`` instance each (the template unit serves them all).
``--root DIR`` installs into a staging tree (an image build, or tests).
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

PROG = "otsm-install-units"
DEFAULT_VENV = "/opt/otsm/venv"
ENV_SYSTEMD_DIR = "OTSM_SYSTEMD_DIR"

SERVICE_UNITS = (
    "otsm-controller@.service",
    "otsm-plant-emulator.service",
    "otsm-trace-record.service",
    "otsm-cpu-latency.service",
)
BENCH_FILES = (  # (source relative to the units dir, destination directory)
    ("80-vcan0.netdev", "/etc/systemd/network"),
    ("80-vcan0.network", "/etc/systemd/network"),
    ("modules-load.d/otsm-vcan.conf", "/etc/modules-load.d"),
)
CAN_LINK = ("80-can.link", "/etc/systemd/network")
CAN_NETWORK_EXAMPLE = "80-can0.network.example"


class InstallError(Exception):
    """Bad input or an unusable source tree: exit status 2."""


def units_dir() -> Path:
    """Where the shipped units are: ``$OTSM_SYSTEMD_DIR``, the checkout's ``systemd/``, or
    ``<prefix>/share/otsm-rt/systemd`` for a wheel install."""
    from otsm_rt import paths

    return paths.shipped_dir("systemd", ENV_SYSTEMD_DIR)


def _default_config_dir() -> Path:
    from otsm_rt import paths

    return paths.config_dir()


@dataclass
class Action:
    """One file to write: ``mode`` is "unit" (always made current) or "config" (only if absent)."""

    src: Path
    dst: Path          # absolute path on the target (without --root)
    content: bytes
    kind: str          # "unit" | "config"
    status: str = ""   # install | update | unchanged | keep

    def describe(self, root: Path, dry_run: bool) -> str:
        verb = {"install": "install", "update": "update", "unchanged": "unchanged",
                "keep": "keep"}[self.status]
        if dry_run and self.status in ("install", "update"):
            verb = f"would {verb}"
        where = _under(root, self.dst)
        if self.status == "keep":
            return f"{verb:<16} {where}  (exists; not overwritten)"
        return f"{verb:<16} {where}  <- {self.src}"


def _under(root: Path, dst: Path) -> Path:
    return root / dst.relative_to("/") if dst.is_absolute() else root / dst


def _read(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise InstallError(f"{path}: not found (is {ENV_SYSTEMD_DIR} or the package install "
                           "complete?)") from None
    except OSError as exc:
        raise InstallError(f"{path}: cannot read: {exc.strerror or exc}") from None


def _check_abs(name: str, value: str) -> str:
    if not value.startswith("/"):
        raise InstallError(f"{name}: must be an absolute path, got {value!r}")
    if re.search(r"[\s\"'\\$%;]", value):
        raise InstallError(f"{name}: {value!r} contains whitespace, quotes or $%\\; which "
                           "systemd command lines would misparse")
    return value.rstrip("/") or "/"


def _parse_bitrate(text: str) -> str:
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([kKmM]?)\s*", text)
    if not m:
        raise InstallError(f"--bitrate: expected bits per second like 500000, 500K or 1M, "
                           f"got {text!r}")
    value = float(m.group(1)) * {"": 1, "k": 1e3, "m": 1e6}[m.group(2).lower()]
    if not (value >= 1 and value == int(value) and value <= 8_000_000):
        raise InstallError(f"--bitrate: {text!r} is not a CAN bit rate (1 .. 8M bit/s)")
    return str(int(value))


def plan(args: argparse.Namespace) -> tuple[list[Action], list[str]]:
    """Every file to write, and warnings; reads sources but writes nothing."""
    src_dir = Path(args.units_dir) if args.units_dir else units_dir()
    if not src_dir.is_dir():
        raise InstallError(f"{src_dir}: unit directory not found (set {ENV_SYSTEMD_DIR})")
    root = Path(args.root)
    prefix = Path(_check_abs("--prefix", args.prefix))
    venv = _check_abs("--venv", args.venv)
    etc_otsm = Path(_check_abs("--config-target", args.config_target))
    if not re.fullmatch(r"[A-Za-z0-9_.:-]+", args.axis):
        raise InstallError(f"--axis: {args.axis!r} is not a valid unit instance name")
    actions: list[Action] = []
    warnings: list[str] = []

    for name in SERVICE_UNITS:
        src = src_dir / name
        text = _read(src).decode()
        if DEFAULT_VENV not in text:
            raise InstallError(f"{src}: no {DEFAULT_VENV} in ExecStart=; cannot apply --venv")
        text = text.replace(DEFAULT_VENV, venv)
        actions.append(Action(src, prefix / name, text.encode(), "unit"))
    if args.bench:
        for rel, dst_dir in BENCH_FILES:
            src = src_dir / rel
            actions.append(Action(src, Path(dst_dir) / Path(rel).name, _read(src), "unit"))
    if args.can:
        rel, dst_dir = CAN_LINK
        actions.append(Action(src_dir / rel, Path(dst_dir) / rel, _read(src_dir / rel), "unit"))
        src = src_dir / CAN_NETWORK_EXAMPLE
        text = _read(src).decode()
        if args.bitrate is not None:
            text, n = re.subn(r"(?m)^BitRate=.*$", f"BitRate={_parse_bitrate(args.bitrate)}",
                              text)
            if n != 1:
                raise InstallError(f"{src}: expected exactly one BitRate= line, found {n}")
        dst = Path("/etc/systemd/network") / CAN_NETWORK_EXAMPLE.removesuffix(".example")
        actions.append(Action(src, dst, text.encode(), "config"))

    cfg_dir = Path(args.config_source) if args.config_source else _default_config_dir()
    src = cfg_dir / "controller.yaml"
    if args.axes is None:
        actions.append(Action(src, etc_otsm / f"{args.axis}.yaml", _read(src), "config"))
    else:
        text = _read(src).decode()
        for k, name in enumerate(instances(args)):
            actions.append(Action(src, etc_otsm / f"{name}.yaml",
                                  with_node_id(text, k, src).encode(), "config"))
    if args.bench:
        src = cfg_dir / "plant.yaml"
        actions.append(Action(src, etc_otsm / "plant.yaml", _read(src), "config"))
        if args.axes is not None and args.axes > 1:
            warnings.append("--bench: otsm-plant-emulator.service emulates one axis (node id "
                            "0, /etc/otsm/plant.yaml); use `otsm-bench --axes N` to emulate "
                            "all of them")

    for a in actions:
        target = _under(root, a.dst)
        if not target.exists():
            a.status = "install"
        elif a.kind == "config":
            a.status = "keep"
        else:
            try:
                same = target.read_bytes() == a.content
            except OSError:
                same = False
            a.status = "unchanged" if same else "update"

    exe = _under(root, Path(venv) / "bin" / "otsm-controller")
    if not exe.exists():
        warnings.append(f"{exe} does not exist: install the package into {venv} "
                        f"(python3 -m venv {venv} && {venv}/bin/pip install otsm-rt) or pass "
                        "--venv with the virtualenv the units should use")
    if venv == "/home" or venv.startswith(("/home/", "/root/", "/run/user/")):
        warnings.append(f"--venv {venv}: the units set ProtectHome=yes, so the service cannot "
                        "see a virtualenv there; use /opt or /usr/local")
    return actions, warnings


def instances(args: argparse.Namespace) -> list[str]:
    """The controller instance names: ``--axis``, or ``axis0`` .. ``axis<N-1>`` with --axes."""
    return [args.axis] if args.axes is None else [f"axis{k}" for k in range(args.axes)]


#: The node id line of the shipped controller.yaml (under ``axis:``).
NODE_ID_LINE = re.compile(r"(?m)^(\s+node_id:[ \t]*)\d+")


def with_node_id(text: str, node_id: int, src: Path) -> str:
    """*text* (a controller.yaml) with its ``axis.node_id`` set to *node_id*, comments kept."""
    text, n = NODE_ID_LINE.subn(lambda m: f"{m.group(1)}{node_id}", text)
    if n != 1:
        raise InstallError(f"{src}: expected exactly one indented node_id: line, found {n}")
    return text


def _write(path: Path, content: bytes) -> None:
    """Atomic replace with mode 0644 (units and configs must be world-readable: DynamicUser)."""
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o755)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(content)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def next_steps(args: argparse.Namespace) -> list[str]:
    inst = " ".join(f"otsm-controller@{name}" for name in instances(args))
    steps = []
    if args.bench:
        steps.append("systemctl restart systemd-modules-load   # or: modprobe -a can can_raw vcan")
    if args.can:
        steps.append("udevadm trigger --subsystem-match=net --action=add   # applies 80-can.link")
    if args.bench or args.can:
        what = " and ".join(n for n, on in (("vcan0", args.bench), ("can0", args.can)) if on)
        steps.append(f"systemctl restart systemd-networkd        # brings up {what}")
    steps += ["systemctl daemon-reload"]
    if args.bench:
        steps += ["systemctl enable --now otsm-plant-emulator"]
    steps += [f"systemctl enable --now {inst}",
              "journalctl " + " ".join(f"-u {i}" for i in inst.split()) + " -f"]
    return steps


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Install the otsm-rt systemd units (and, with --bench, the vcan0 network "
                    "and module files) plus an example config that is never overwritten.")
    p.add_argument("--prefix", default="/etc/systemd/system",
                   help="directory for the .service units (default: %(default)s)")
    p.add_argument("--root", default="/",
                   help="install into this tree instead of / (image builds, tests)")
    p.add_argument("--bench", action="store_true",
                   help="also install 80-vcan0.netdev/.network (systemd-networkd), "
                        "modules-load.d/otsm-vcan.conf and /etc/otsm/plant.yaml")
    p.add_argument("--can", action="store_true",
                   help="also install 80-can.link (txqueuelen) and 80-can0.network for a real "
                        "can0 (the latter only if absent)")
    p.add_argument("--bitrate", default=None,
                   help="with --can: bit rate for 80-can0.network, e.g. 500K (default: the "
                        "example's 1M)")
    p.add_argument("--venv", default=DEFAULT_VENV,
                   help="virtualenv holding otsm-controller/otsm-plant/otsm-trace; rewrites "
                        "ExecStart= (default: %(default)s)")
    p.add_argument("--axis", default="axis0",
                   help="instance/config name: <config-target>/<axis>.yaml (default: %(default)s)")
    p.add_argument("--axes", type=int, default=None, metavar="N",
                   help="set up N axes on one bus: <config-target>/axis0.yaml .. "
                        "axis<N-1>.yaml with node ids 0..N-1 (instead of --axis)")
    p.add_argument("--config-target", default="/etc/otsm",
                   help="directory for the YAML configs (default: %(default)s)")
    p.add_argument("--config-source", default=None,
                   help="directory holding controller.yaml/plant.yaml (default: the package's "
                        "config/)")
    p.add_argument("--units-dir", default=None,
                   help=f"directory holding the shipped units (default: ${ENV_SYSTEMD_DIR}, the "
                        "checkout's systemd/, or <prefix>/share/otsm-rt/systemd)")
    p.add_argument("--dry-run", action="store_true", help="print what would be done, change nothing")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """0 = done (warnings may be printed), 1 = a file could not be written, 2 = bad input."""
    args = build_parser().parse_args(argv)
    if args.bitrate is not None and not args.can:
        print(f"{PROG}: error: --bitrate needs --can", file=sys.stderr)
        return 2
    from otsm_rt.codec import NODE_MAX

    if args.axes is not None and not 1 <= args.axes <= NODE_MAX + 1:
        print(f"{PROG}: error: --axes: 1 .. {NODE_MAX + 1} axes (one node id each), got "
              f"{args.axes}", file=sys.stderr)
        return 2
    if args.axes is not None and args.axis != "axis0":
        print(f"{PROG}: error: --axes names the instances axis0..axisN-1: drop --axis",
              file=sys.stderr)
        return 2
    root = Path(args.root)
    try:
        if not root.is_dir():
            raise InstallError(f"--root: {root} is not a directory")
        actions, warnings = plan(args)
    except InstallError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    for a in actions:
        if not args.dry_run and a.status in ("install", "update"):
            target = _under(root, a.dst)
            try:
                _write(target, a.content)
            except OSError as exc:
                print(f"{PROG}: error: cannot write {target}: {exc.strerror or exc} (run as "
                      "root, or use --root DIR)", file=sys.stderr)
                return 1
        print(a.describe(root, args.dry_run))
    for w in warnings:
        print(f"{PROG}: warning: {w}", file=sys.stderr)
    print()
    if args.dry_run:
        print("dry run: nothing was changed. Without --dry-run, then run:")
    elif root.resolve() != Path("/"):
        print(f"installed under {root}; on the target system run:")
    else:
        print("next:")
    for step in next_steps(args):
        print(f"  {step}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
