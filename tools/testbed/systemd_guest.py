"""Run a command in a user-mode-Linux guest that boots systemd as PID 1, with otsm-rt installed.

Why: the shipped units (``systemd/``) are what a target controller runs, and only a real systemd
shows whether they start, say READY=1, get restarted by the watchdog, keep their sandbox and log
to the journal. This machine (and CI) has no systemd as PID 1 and no SocketCAN, but Debian's UML
kernel boots systemd 252 from an ext4 image and has every CAN module. The hostfs root of
``uml.py`` cannot carry it (files made by a non-root user come out owned by root; PrivateTmp dirs
get the wrong mode), hence a real root file system:

1. *Image* (cached): ``debootstrap --variant=minbase`` of Debian bookworm with :data:`PACKAGES`
   from the Debian archive apt already uses here, the UML kernel's CAN modules, systemd-networkd
   enabled, no getty, a driver unit, and a virtualenv at ``/opt/otsm/venv`` holding otsm-rt's
   dependencies (wheels built on the host, pinned to the versions the host tests run with:
   the guest has no network). Turned into an image with ``mkfs.ext4 -d`` (no loop mount) and
   kept zstd-compressed under :func:`otsm_tools.testbed.uml.cache_dir`, keyed on the recipe
   version, the package list, the kernel release and the dependency wheels (about 100 s to
   build, once).
2. *Run*: the image is restored to a temp file and booted read-only behind a fresh copy-on-write
   file (``ubd0=COW,IMAGE``) with ``init=/lib/systemd/systemd``. The driver unit mounts the run's
   share dir (hostfs) at :data:`SHARE_MOUNT`, installs the checkout's wheel into
   ``/opt/otsm/venv`` and runs the command there, its stdout/stderr streamed back live; it then
   powers the guest off (``SuccessAction=``/``FailureAction=poweroff``). Results come back
   through the share dir. Boot, consoles, timeouts and cleanup are :func:`uml.boot`'s.

Usage::

    python3 -m otsm_tools.testbed.systemd_guest [--timeout S] [--share DIR] [-v] -- CMD ARGS...
    python3 -m otsm_tools.testbed.systemd_guest --build     # build (or find) the cached image
    python3 -m otsm_tools.testbed.systemd_guest --check     # exit 0 when a guest can run here

CMD runs as root in the guest, in the share dir (default: a temp dir, removed afterwards), with
systemd's service environment. Exit status: the command's; 124 timeout; 125 guest or image error;
2 bad usage. Building the image needs root (debootstrap, chroot), debootstrap, e2fsprogs and
zstd; running it needs user-mode-linux and zstd (``tools/install`` installs them).
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import glob
import hashlib
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from otsm_tools.testbed import uml

#: Bump when the image recipe below changes: a new key, so a cached image is rebuilt.
RECIPE_VERSION = 2
SUITE = "bookworm"
#: What the guest needs beyond minbase: systemd as init with udev (vcan0 stays "pending"
#: without it), networkd (in systemd), dbus and nss for DynamicUser, ip/modprobe, Python with
#: venv, candump for people debugging a run, ps/pgrep.
PACKAGES = (
    "systemd",
    "systemd-sysv",
    "udev",
    "libnss-systemd",
    "dbus",
    "iproute2",
    "kmod",
    "python3",
    "python3-venv",
    "can-utils",
    "procps",
)
GUEST_VENV = "/opt/otsm/venv"
SHARE_MOUNT = "/run/otsm-host"
IMAGE_SIZE = "1G"
DEFAULT_MEM = "1536M"
DEFAULT_TIMEOUT = 900.0
#: systemd reaching multi-user.target in UML takes ~10 s; this is a hang guard.
DEFAULT_BOOT_TIMEOUT = 240.0
#: The guest's own bound on the command (the host's --timeout kills UML as the last resort).
DRIVER_MAX_S = 7200
HOST_TOOLS = {"debootstrap": "debootstrap", "mkfs.ext4": "e2fsprogs", "zstd": "zstd",
              "chroot": "coreutils"}
ENV_MIRROR = "OTSM_DEBIAN_MIRROR"
KEEP_IMAGES = 3  # cached images (other checkouts' dependency sets) kept besides the newest

_DRIVER_UNIT = f"""\
[Unit]
Description=otsm-rt guest driver: run the host's command, then power off
After=multi-user.target
SuccessAction=poweroff
FailureAction=poweroff

[Service]
Type=exec
ExecStart=/usr/local/sbin/otsm-guest-driver
# A backstop only: the command's own limit comes from the kernel command line (otsm.timeout=).
RuntimeMaxSec={DRIVER_MAX_S}
StandardOutput=journal+console

[Install]
WantedBy=multi-user.target
"""

# Reads otsm.share=, otsm.token=, otsm.timeout= from the kernel command line, speaks uml.boot's
# console protocol (ready / exit=N / setup-failed) and streams the command's output on tty1/tty2.
_DRIVER_SCRIPT = f"""\
#!/bin/sh
# otsm-rt guest driver (systemd_guest.py): mount the host's share, run ./guest-run, report.
S= T= TO={DRIVER_MAX_S}
for w in $(cat /proc/cmdline); do
  case $w in
    otsm.share=*) S=${{w#otsm.share=}} ;;
    otsm.token=*) T=${{w#otsm.token=}} ;;
    otsm.timeout=*) TO=${{w#otsm.timeout=}} ;;
  esac
done
say() {{ printf '\\n%s %s\\n' "$T" "$*" > /dev/console; }}
mkdir -p {SHARE_MOUNT} && mount -t hostfs -o "$S" none {SHARE_MOUNT} ||
  {{ say "setup-failed cannot mount the host dir $S (hostfs)"; exit 1; }}
[ -r {SHARE_MOUNT}/guest-run ] || {{ say "setup-failed no guest-run in $S"; exit 1; }}
stty -F /dev/tty1 -opost -echo 2>/dev/null; stty -F /dev/tty2 -opost -echo 2>/dev/null
say ready
cd {SHARE_MOUNT} && timeout -k 10 "$TO" /bin/sh ./guest-run </dev/null >/dev/tty1 2>/dev/tty2
RC=$?
stty -F /dev/tty1 -opost 2>/dev/null; stty -F /dev/tty2 -opost 2>/dev/null
echo "$RC" > {SHARE_MOUNT}/rc
sync
say "exit=$RC"
exit "$RC"
"""


class ImageError(uml.UmlError):
    """The root image could not be built or restored (the message says why)."""


@dataclass
class SystemdRun:
    """What one :func:`run` did, with the time each phase took (seconds)."""

    returncode: int
    guest: uml.GuestResult | None = None
    run_dir: str = ""  # the run's temp dir (restored image, COW file, UML's files): gone after
    image: str = ""
    built: bool = False
    wheels_s: float = 0.0
    image_s: float = 0.0
    restore_s: float = 0.0
    boot_to_poweroff_s: float = 0.0


# ----------------------------------------------------------------------------- host checks


def _which(name: str) -> str | None:
    return shutil.which(name, path=uml.SYSTEM_PATH + ":" + os.environ.get("PATH", ""))


def debian_mirror(paths: Sequence[str] | None = None) -> str:
    """The Debian archive apt already uses here for :data:`SUITE` (``$OTSM_DEBIAN_MIRROR`` wins).

    Reads one-line ``deb URI SUITE ...`` entries and deb822 ``.sources`` stanzas; ImageError when
    none serves the suite itself (security and -updates archives are not bootstrap mirrors).
    """
    if os.environ.get(ENV_MIRROR):
        return os.environ[ENV_MIRROR]
    if paths is None:
        paths = ["/etc/apt/sources.list", *sorted(glob.glob("/etc/apt/sources.list.d/*"))]
    for path in paths:
        try:
            text = Path(path).read_text(errors="replace")
        except OSError:
            continue
        if path.endswith(".sources"):
            for stanza in re.split(r"\n\s*\n", text):
                fields: dict[str, str] = {}
                for line in stanza.splitlines():
                    if line.strip().startswith("#") or ":" not in line:
                        continue
                    key, _, value = line.partition(":")
                    fields[key.strip().lower()] = value.strip()
                if "deb" in fields.get("types", "").split() and fields.get("enabled", "yes") != "no":
                    if SUITE in fields.get("suites", "").split():
                        return fields.get("uris", "").split()[0]
            continue
        for line in text.splitlines():
            line = re.sub(r"\[[^]]*\]", " ", line.split("#", 1)[0]).split()
            if len(line) >= 3 and line[0] == "deb" and line[2] == SUITE:
                return line[1]
    raise ImageError(
        f"no Debian {SUITE} archive in /etc/apt/sources.list*: add one, or set {ENV_MIRROR}"
    )


def host_reason(need_build: bool = True) -> str | None:
    """None when a systemd guest can run here (and, with *need_build*, its image be built)."""
    try:
        uml.check_host(need_can=True)
    except uml.UmlError as exc:
        return str(exc)
    tools = HOST_TOOLS if need_build else {"zstd": "zstd"}
    missing = sorted({pkg for tool, pkg in tools.items() if not _which(tool)})
    if missing:
        return f"the systemd guest needs {', '.join(missing)}: apt-get install {' '.join(missing)}"
    if need_build and os.geteuid() != 0:
        return "building the guest image needs root (debootstrap, chroot)"
    return None


# ----------------------------------------------------------------------------- wheels


def _pip_env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("PIP_DISABLE_PIP_VERSION_CHECK", "1")
    return env


def build_wheels(checkout: str | os.PathLike, dest: str | os.PathLike,
                 python: str | None = None) -> tuple[Path, list[Path]]:
    """Wheels of the checkout and of its runtime dependencies, into *dest*.

    The dependencies are pinned to what *python*'s environment has installed (``pip freeze``),
    so the guest runs the versions the host tests ran with. Returns (project, dependencies).
    """
    py = python or sys.executable
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    # setuptools builds in the source tree (build/, *.egg-info): build from a copy instead.
    src = dest / "src"
    shutil.copytree(checkout, src, symlinks=True, ignore=shutil.ignore_patterns(
        ".git", ".venv", "build", "*.egg-info", "__pycache__", ".*_cache", ".hypothesis", "out"))
    freeze = subprocess.run([py, "-m", "pip", "freeze", "--exclude-editable"],
                            capture_output=True, text=True, env=_pip_env(), check=False)
    if freeze.returncode != 0:
        raise ImageError(f"pip freeze failed: {freeze.stderr.strip()}")
    pins = dest / "constraints.txt"
    pins.write_text("".join(line + "\n" for line in freeze.stdout.splitlines()
                            if re.match(r"^[A-Za-z0-9_.-]+==", line)))
    proc = subprocess.run(
        [py, "-m", "pip", "wheel", "-q", "--wheel-dir", str(dest), "-c", str(pins),
         str(src)],
        capture_output=True, text=True, env=_pip_env(), check=False,
    )
    shutil.rmtree(src, ignore_errors=True)
    if proc.returncode != 0:
        raise ImageError(f"pip wheel {checkout} failed:\n{proc.stderr.strip()[-3000:]}")
    wheels = sorted(dest.glob("*.whl"))
    project = [w for w in wheels if w.name.startswith("otsm_rt-")]
    if len(project) != 1:
        raise ImageError(f"expected one otsm_rt wheel in {dest}, found {[w.name for w in project]}")
    return project[0], [w for w in wheels if w not in project]


# ----------------------------------------------------------------------------- the image


def image_key(kernel_release: str, dep_wheels: Sequence[Path]) -> str:
    """What the cached image depends on, hashed: recipe, packages, kernel, dependency wheels."""
    spec = {
        "recipe": RECIPE_VERSION,
        "suite": SUITE,
        "packages": sorted(PACKAGES),
        "kernel": kernel_release,
        "wheels": sorted(w.name for w in dep_wheels),
        "driver": hashlib.sha256((_DRIVER_UNIT + _DRIVER_SCRIPT).encode()).hexdigest(),
    }
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]


def image_dir() -> Path:
    return Path(uml.cache_dir()) / "systemd-guest"


def _run(cmd: Sequence[str], what: str, log: Callable[[str], None] | None = None,
         env: dict[str, str] | None = None, timeout: float = 900) -> str:
    """Run a build step; ImageError naming *what* (with the output's tail) when it fails."""
    t0 = time.monotonic()
    try:
        proc = subprocess.run(list(cmd), capture_output=True, text=True, env=env,
                              timeout=timeout, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise ImageError(f"{what}: {exc}") from exc
    if proc.returncode != 0:
        tail = (proc.stdout + proc.stderr).strip()[-3000:]
        raise ImageError(f"{what} failed (exit {proc.returncode}):\n{tail}")
    if log:
        log(f"systemd-guest: {what}: {time.monotonic() - t0:.1f} s")
    return proc.stdout


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """One image build at a time on this machine (parallel runs wait, then reuse it)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _chroot_env() -> dict[str, str]:
    """A clean environment for commands in the new root (no host PIP_*/PYTHON* settings)."""
    return {"PATH": uml.SYSTEM_PATH, "HOME": "/root", "LANG": "C.UTF-8",
            "PIP_CONFIG_FILE": "/dev/null", "PIP_DISABLE_PIP_VERSION_CHECK": "1"}


def _customise(root: Path, kernel_release: str, dep_wheels: Sequence[Path],
               log: Callable[[str], None] | None) -> None:
    """Everything on top of debootstrap: modules, boot config, driver, the venv's dependencies."""
    # CAN modules of the UML kernel, so systemd-modules-load (modules-load.d/otsm-vcan.conf)
    # finds them by name.
    src = Path(uml.UML_MODULES) / kernel_release
    dst = root / "lib/modules" / kernel_release
    for mod in uml.module_paths(str(src)):
        rel = Path(mod).relative_to(src)
        (dst / rel.parent).mkdir(parents=True, exist_ok=True)
        shutil.copy2(mod, dst / rel)
    for meta in ("modules.order", "modules.builtin", "modules.builtin.modinfo"):
        if (src / meta).exists():
            shutil.copy2(src / meta, dst / meta)
    env = _chroot_env()
    _run(["chroot", str(root), "depmod", kernel_release], "depmod in the image", log, env)

    etc = root / "etc"
    (etc / "fstab").write_text("/dev/ubda / ext4 rw,noatime 0 0\n")
    (etc / "hostname").write_text("otsm-guest\n")
    system = etc / "systemd/system"
    # No login prompts on the consoles (tty1/tty2 carry the command's output), no timers.
    (system / "getty.target").unlink(missing_ok=True)
    (system / "getty.target").symlink_to("/dev/null")
    shutil.rmtree(system / "getty.target.wants", ignore_errors=True)
    shutil.rmtree(system / "timers.target.wants", ignore_errors=True)
    (system / "multi-user.target.wants/e2scrub_reap.service").unlink(missing_ok=True)
    driver = root / "usr/local/sbin/otsm-guest-driver"
    driver.write_text(_DRIVER_SCRIPT)
    driver.chmod(0o755)
    (system / "otsm-guest-driver.service").write_text(_DRIVER_UNIT)
    _run(["chroot", str(root), "systemctl", "enable", "systemd-networkd.service",
          "otsm-guest-driver.service"], "systemctl enable in the image", log, env)

    # The venv with otsm-rt's dependencies; the project itself is installed at each run.
    wheels = root / "tmp/otsm-wheels"
    wheels.mkdir(parents=True)
    for w in dep_wheels:
        shutil.copy2(w, wheels / w.name)
    _run(["chroot", str(root), "python3", "-m", "venv", GUEST_VENV], "python3 -m venv", log, env)
    _run(["chroot", str(root), f"{GUEST_VENV}/bin/pip", "install", "-q", "--no-index",
          "--no-deps", "--no-cache-dir", *[f"/tmp/otsm-wheels/{w.name}" for w in dep_wheels]],
         "pip install the dependencies into the image's venv", log, env)
    shutil.rmtree(wheels)
    # Nothing in the guest uses these; smaller image, faster restore.
    for junk in ("var/cache/apt/archives", "var/lib/apt/lists", "usr/share/doc",
                 "usr/share/man", "usr/share/locale", "usr/share/info"):
        path = root / junk
        if path.is_dir():
            for child in path.iterdir():
                if child.is_dir() and not child.is_symlink():
                    shutil.rmtree(child)
                elif child.name != "lock":
                    child.unlink()


def build_image(dest: Path, kernel_release: str, dep_wheels: Sequence[Path],
                log: Callable[[str], None] | None = None) -> None:
    """debootstrap + :func:`_customise` + ``mkfs.ext4 -d`` + zstd, into *dest* (atomically)."""
    reason = host_reason(need_build=True)
    if reason:
        raise ImageError(reason)
    mirror = debian_mirror()
    work = Path(tempfile.mkdtemp(prefix="build-", dir=dest.parent))
    try:
        root = work / "root"
        debs = dest.parent / "debs"
        debs.mkdir(exist_ok=True)
        _run(["debootstrap", "--variant=minbase", f"--include={','.join(PACKAGES)}",
              f"--cache-dir={debs}", SUITE, str(root), mirror],
             f"debootstrap {SUITE} from {mirror}", log, timeout=1800)
        _customise(root, kernel_release, dep_wheels, log)
        img = work / "root.ext4"
        _run(["mkfs.ext4", "-q", "-F", "-L", "otsm-guest", "-d", str(root), str(img),
              IMAGE_SIZE], "mkfs.ext4 -d", log)
        tmp = work / "root.ext4.zst"
        _run(["zstd", "-q", "-T0", "-3", str(img), "-o", str(tmp)], "zstd", log)
        os.replace(tmp, dest)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _prune(keep: Path) -> None:
    images = sorted(keep.parent.glob("image-*.ext4.zst"), key=lambda p: p.stat().st_mtime)
    for old in [p for p in images if p != keep][:-KEEP_IMAGES or None]:
        with contextlib.suppress(OSError):
            old.unlink()


def ensure_image(dep_wheels: Sequence[Path], kernel_release: str, *, rebuild: bool = False,
                 log: Callable[[str], None] | None = None) -> tuple[Path, bool]:
    """The cached image for this key, built first when missing; returns (path, built now)."""
    key = image_key(kernel_release, dep_wheels)
    dest = image_dir() / f"image-{key}.ext4.zst"
    with _locked(image_dir() / ".lock"):
        if dest.is_file() and not rebuild:
            os.utime(dest)  # most recently used: kept by _prune
            return dest, False
        build_image(dest, kernel_release, dep_wheels, log)
        _prune(dest)
        return dest, True


def restore_image(zst: Path, dest: Path) -> None:
    """Decompress the cached image (sparse) for one or more boots behind COW files."""
    _run(["zstd", "-q", "-d", "-f", str(zst), "-o", str(dest)], "restore the image")


# ----------------------------------------------------------------------------- the run


def render_guest_run(cmd: Sequence[str], project_wheel: str) -> str:
    """./guest-run, executed by the driver in the share dir: install the checkout, run *cmd*."""
    q = shlex.quote
    return "\n".join([
        "# otsm-rt systemd guest: generated by systemd_guest.py for one run",
        f"{GUEST_VENV}/bin/pip install -q --no-index --no-deps --no-cache-dir "
        f"--disable-pip-version-check {q(project_wheel)} >&2 ||"
        " { echo 'systemd-guest: cannot install the otsm-rt wheel' >&2; exit 125; }",
        f"{GUEST_VENV}/bin/pip check --disable-pip-version-check >&2 ||"
        " { echo 'systemd-guest: the venv lacks a dependency (pip check)' >&2; exit 125; }",
        f"exec {' '.join(q(a) for a in cmd)}",
        "",
    ])


def run(
    cmd: Sequence[str],
    *,
    share: str | None = None,
    checkout: str | None = None,
    rebuild: bool = False,
    workdir: str | None = None,
    log: Callable[[str], None] | None = None,
    **options: Any,
) -> SystemdRun:
    """Build wheels, get the image, boot systemd, run *cmd* in *share*, power off, clean up.

    *options* are :func:`uml.boot`'s (timeout, boot_timeout, mem, cpu, pin, stdout, stderr,
    keep_log, verbose, kernel_args), with this guest's defaults for timeout, boot timeout and
    memory. Raises ImageError / uml.UmlError when the guest cannot run the command; a timeout is
    not an exception (returncode 124). Every temp file (restored image, COW file, wheels) is
    removed on every path; the share dir is the caller's (a temp one is made and removed when
    None).
    """
    if not cmd:
        raise ValueError("no command given")
    options.setdefault("timeout", DEFAULT_TIMEOUT)
    options.setdefault("boot_timeout", DEFAULT_BOOT_TIMEOUT)
    options.setdefault("mem", DEFAULT_MEM)
    timeout = options["timeout"]
    say = log or (lambda _msg: None)
    checkout = os.path.abspath(checkout or Path(__file__).resolve().parents[2])
    kernel_path = uml.check_host(need_can=True)
    release = uml.kernel_version(kernel_path)
    options["cpu"] = uml.resolve_cpu(options.get("cpu"), options.get("pin", True))
    base = uml.work_base(workdir)
    run_dir = tempfile.mkdtemp(prefix="otsm-uml-sd-", dir=base)
    own_share = share is None
    share_dir = tempfile.mkdtemp(prefix="otsm-sd-share-", dir=base) if own_share else share
    share_dir = uml.safe_path(os.path.abspath(share_dir), "share dir")
    out = SystemdRun(returncode=uml.EXIT_GUEST_ERROR, run_dir=run_dir)
    wheel_dir = os.path.join(share_dir, ".otsm-wheels")
    try:
        t = time.monotonic()
        project, deps = build_wheels(checkout, os.path.join(run_dir, "wheels"))
        os.makedirs(wheel_dir, exist_ok=True)
        shutil.copy2(project, os.path.join(wheel_dir, project.name))
        out.wheels_s = time.monotonic() - t
        say(f"systemd-guest: wheels built in {out.wheels_s:.1f} s")

        t = time.monotonic()
        zst, out.built = ensure_image(deps, release, rebuild=rebuild, log=log)
        out.image, out.image_s = str(zst), time.monotonic() - t
        say(f"systemd-guest: image {zst.name} {'built' if out.built else 'cached'} "
            f"({out.image_s:.1f} s)")
        t = time.monotonic()
        image = os.path.join(run_dir, "root.ext4")
        restore_image(zst, Path(image))
        out.restore_s = time.monotonic() - t
        say(f"systemd-guest: image restored in {out.restore_s:.1f} s")

        with open(os.path.join(share_dir, "guest-run"), "w") as fh:
            fh.write(render_guest_run(
                cmd, f"{SHARE_MOUNT}/.otsm-wheels/{project.name}"))
        token = uml.new_token()
        cow = os.path.join(run_dir, "root.cow")
        guest_args = [
            f"ubd0={cow},{image}",
            "root=/dev/ubda",
            "rw",
            "init=/lib/systemd/systemd",
            f"otsm.share={share_dir}",
            f"otsm.token={token}",
        ]
        if timeout is not None:
            guest_args.append(f"otsm.timeout={max(1, int(timeout) - 30)}")
        t = time.monotonic()
        res = uml.boot(kernel_path, guest_args, run_dir=run_dir, token=token,
                       rc_file=os.path.join(share_dir, "rc"),
                       mem_base=base if workdir else None, what="systemd, ext4 image",
                       **options)
        out.boot_to_poweroff_s = time.monotonic() - t
        out.guest, out.returncode = res, res.returncode
        return out
    finally:
        with uml.signals_blocked():
            shutil.rmtree(run_dir, ignore_errors=True)
            shutil.rmtree(wheel_dir, ignore_errors=True)
            for name in ("guest-run", "rc"):
                with contextlib.suppress(OSError):
                    os.unlink(os.path.join(share_dir, name))
            if own_share:
                shutil.rmtree(share_dir, ignore_errors=True)


# ----------------------------------------------------------------------------- CLI


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="systemd_guest",
        description="Run a command in a user-mode-Linux guest booted with systemd as PID 1 and "
        f"otsm-rt installed in {GUEST_VENV}; exit with the command's exit code.",
        epilog="exit status: the command's; 124 timeout; 125 guest or image error",
    )
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT, metavar="S",
                   help=f"kill the guest after S seconds (exit 124; default {DEFAULT_TIMEOUT:g})")
    p.add_argument("--boot-timeout", type=float, default=DEFAULT_BOOT_TIMEOUT, metavar="S",
                   help="give up when systemd has not started the command after S s")
    p.add_argument("--share", default=None, metavar="DIR",
                   help=f"host dir mounted at {SHARE_MOUNT} in the guest and the command's cwd "
                   "(results go there; default: a temp dir, removed afterwards)")
    p.add_argument("--mem", default=DEFAULT_MEM, help=f"guest memory (default {DEFAULT_MEM})")
    p.add_argument("--cpu", type=int, default=None, metavar="N", help="host CPU to pin to")
    p.add_argument("--rebuild", action="store_true", help="rebuild the cached image first")
    p.add_argument("--build", action="store_true",
                   help="only build (or find) the cached image and print its path")
    p.add_argument("--check", action="store_true",
                   help="only check that a systemd guest can run here (exit 0) or say why not")
    p.add_argument("--keep-log", action="store_true", help="keep the guest console log file")
    p.add_argument("-v", "--verbose", action="store_true", help="show the guest's console")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    opts, cmd = (argv[: argv.index("--")], argv[argv.index("--") + 1 :]) if "--" in argv else (
        argv, [])
    p = _parser()
    args = p.parse_args(opts)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    if args.check:
        reason = host_reason()
        if reason:
            log(f"systemd-guest: {reason}")
            return 1
        log("systemd-guest: a systemd guest can run here")
        return 0
    try:
        if args.build:
            with tempfile.TemporaryDirectory() as tmp:
                _project, deps = build_wheels(Path(__file__).resolve().parents[2], tmp)
                release = uml.kernel_version(uml.check_host(need_can=True))
                path, built = ensure_image(deps, release, rebuild=args.rebuild, log=log)
            print(path)
            log(f"systemd-guest: {'built' if built else 'cached'}: {path}")
            return 0
        if not cmd:
            p.error("no command: use systemd_guest [options] -- CMD ARGS...")
        res = run(cmd, share=args.share, timeout=args.timeout, boot_timeout=args.boot_timeout,
                  mem=args.mem, cpu=args.cpu, rebuild=args.rebuild, keep_log=args.keep_log,
                  verbose=args.verbose, log=log)
    except ValueError as exc:
        log(f"systemd-guest: {exc}")
        return 2
    except uml.UmlError as exc:
        log(f"systemd-guest: {exc}")
        return uml.EXIT_GUEST_ERROR
    except KeyboardInterrupt:
        log("systemd-guest: interrupted; the guest was stopped")
        return 130
    log(f"systemd-guest: wheels {res.wheels_s:.1f} s, image {res.image_s:.1f} s"
        f"{' (built)' if res.built else ''}, restore {res.restore_s:.1f} s, "
        f"boot->poweroff {res.boot_to_poweroff_s:.1f} s, exit {res.returncode}")
    return res.returncode


if __name__ == "__main__":
    sys.exit(main())
