"""`vtms-ecu doctor`: is this controller ready to run the service?

It checks, in this order, and exits with the code of the first class that fails (every check
still runs and prints its line, so one run shows everything that is wrong):

    0  every check passed (warnings do not fail)
    2  the configuration does not load (the code of every start-up error of vtms-ecu)
    3  the CAN interface does not exist, or is not a CAN interface
    4  the CAN interface is down or unusable: not up, no carrier (bus-off), a bit rate other
       than the configured one, or the bus cannot be opened
    5  the DBC file does not load or breaks the contract, or the input map does not fit its DBC
    6  the vehicle file does not load
    7  the state directory is missing or not writable, or the state file is unreadable
    8  the clock is not sane: wall clock before 2024 or after 2100, behind the state file's
       last save, or a monotonic clock that does not advance or is coarser than 1 ms

SocketCAN interfaces are inspected through /sys/class/net and, when iproute2 is installed,
``ip -details -json link show`` (bit rate, bus state, restart-ms); then the bus is opened once
with python-can (unless the interface check already failed), which also proves that the
process may create CAN sockets. Other python-can interfaces are only opened.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path

from vtms_ecu.cli.config import add_config_file_option, add_set_option, parse_overrides
from vtms_ecu.config import ServiceConfig, load_config
from vtms_ecu.errors import VtmsError

EXIT_OK = 0
EXIT_CONFIG = 2
EXIT_INTERFACE_MISSING = 3
EXIT_INTERFACE_DOWN = 4
EXIT_DBC = 5
EXIT_VEHICLE = 6
EXIT_STATE_DIR = 7
EXIT_CLOCK = 8

SYS_CLASS_NET = Path("/sys/class/net")
ARPHRD_CAN = 280  # include/uapi/linux/if_arp.h
IFF_UP = 0x1
CLOCK_FLOOR_S = datetime(2024, 1, 1, tzinfo=timezone.utc).timestamp()
CLOCK_CEILING_S = datetime(2100, 1, 1, tzinfo=timezone.utc).timestamp()
MONOTONIC_RESOLUTION_MAX_S = 1e-3
# A state file saved up to this much "in the future" is still fine (file systems round mtimes).
STATE_MTIME_SLACK_S = 5.0


@dataclass(frozen=True)
class Check:
    name: str
    status: str  # "ok" | "warn" | "fail"
    detail: str
    code: int = EXIT_OK  # the exit code this check stands for when it fails


def _ok(name: str, detail: str) -> Check:
    return Check(name, "ok", detail)


def _warn(name: str, detail: str) -> Check:
    return Check(name, "warn", detail)


def _fail(name: str, detail: str, code: int) -> Check:
    return Check(name, "fail", detail, code)


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "doctor",
        help="check the CAN interface, DBC, vehicle file, state directory and clock",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_config_file_option(p)
    add_set_option(p, "a command-line value for FIELD (repeatable), as `config show --set`")
    p.add_argument("--inputs", help="input map to check (same as --set inputs=MAP)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.set_defaults(run=run)


# --- the CAN interface ---------------------------------------------------------------------


def check_interface(
    config: ServiceConfig,
    sys_class_net: Path = SYS_CLASS_NET,
    ip_details: Callable[[str], dict[str, object] | None] | None = None,
) -> list[Check]:
    if config.interface == "socketcan" and sys_class_net.is_dir():
        checks = _check_netdev(config, sys_class_net, ip_details or ip_link_details)
        if any(c.status == "fail" for c in checks):
            return checks
    else:
        checks = []
    return [*checks, _open_bus(config)]


def _check_netdev(
    config: ServiceConfig,
    sys_class_net: Path,
    ip_details: Callable[[str], dict[str, object] | None],
) -> list[Check]:
    name, channel = "interface", config.channel
    dev = sys_class_net / channel
    if not dev.exists():
        return [_fail(name, f"no network interface {channel!r}", EXIT_INTERFACE_MISSING)]
    dev_type = int(_read(dev / "type") or -1)
    if dev_type != ARPHRD_CAN:
        detail = f"{channel} is not a CAN interface (ARPHRD type {dev_type})"
        return [_fail(name, detail, EXIT_INTERFACE_MISSING)]
    flags = int(_read(dev / "flags") or "0", 16)
    if not flags & IFF_UP:
        detail = f"{channel} is down (ip link set {channel} up, or deploy/can-up.sh {channel})"
        return [_fail(name, detail, EXIT_INTERFACE_DOWN)]
    # sysfs "flags" holds the administrative flags only; the carrier is a file of its own.
    if _read(dev / "carrier") != "1":
        detail = f"{channel} is up but has no carrier (bus-off, or no transceiver power)"
        return [_fail(name, detail, EXIT_INTERFACE_DOWN)]
    checks = [_ok(name, f"{channel} exists, is a CAN interface and is up")]
    details = ip_details(channel)
    if details is None:
        return [*checks, _warn("bus", "iproute2 not available: bit rate and state not checked")]
    return checks + check_can_details(details, config)


def ip_link_details(channel: str) -> dict[str, object] | None:
    """The first object of ``ip -details -json link show dev CHANNEL``; None without iproute2."""
    ip = shutil.which("ip") or next(
        (p for p in ("/usr/sbin/ip", "/sbin/ip") if os.access(p, os.X_OK)), None
    )
    if ip is None:
        return None
    try:
        out = subprocess.run(
            [ip, "-details", "-json", "link", "show", "dev", channel],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout
        parsed = json.loads(out)
    except (OSError, subprocess.SubprocessError, json.JSONDecodeError):
        return None
    return parsed[0] if isinstance(parsed, list) and parsed else None


def check_can_details(details: dict[str, object], config: ServiceConfig) -> list[Check]:
    """Bus state, bit rate and restart-ms from iproute2's JSON link details."""
    linkinfo = details.get("linkinfo")
    kind = linkinfo.get("info_kind") if isinstance(linkinfo, dict) else None
    if kind == "vcan":
        return [_ok("bus", "virtual CAN (no bit rate, no bus state)")]
    data = linkinfo.get("info_data") if isinstance(linkinfo, dict) else None
    if kind != "can" or not isinstance(data, dict):
        return [_warn("bus", f"link kind {kind!r}: bit rate and state not checked")]
    checks = []
    state = str(data.get("state", "unknown"))
    if state in ("BUS-OFF", "STOPPED"):
        checks.append(_fail("bus", f"controller state {state}", EXIT_INTERFACE_DOWN))
    elif state == "ERROR-ACTIVE":
        checks.append(_ok("bus", f"controller state {state}"))
    else:
        checks.append(_warn("bus", f"controller state {state} (errors on the bus)"))
    timing = data.get("bittiming")
    bitrate = timing.get("bitrate") if isinstance(timing, dict) else None
    if bitrate != config.bitrate:
        detail = f"bit rate {bitrate} bit/s, configured {config.bitrate} bit/s"
        checks.append(_fail("bitrate", detail, EXIT_INTERFACE_DOWN))
    else:
        checks.append(_ok("bitrate", f"{bitrate} bit/s as configured"))
    restart_ms = data.get("restart_ms", 0)
    if not restart_ms:
        detail = "restart-ms is 0: after bus-off the controller stays off until restarted"
        checks.append(_warn("restart", detail))
    else:
        checks.append(_ok("restart", f"automatic restart {restart_ms} ms after bus-off"))
    return checks


def _open_bus(config: ServiceConfig) -> Check:
    import can

    where = f"{config.interface}:{config.channel}"
    try:
        bus = can.Bus(interface=config.interface, channel=config.channel, fd=config.fd)
    except can.CanInterfaceNotImplementedError as exc:
        return _fail("bus-open", f"{where}: {exc}", EXIT_INTERFACE_MISSING)
    except (can.CanError, OSError, ValueError) as exc:
        return _fail("bus-open", f"{where}: cannot open the bus ({exc})", EXIT_INTERFACE_DOWN)
    bus.shutdown()
    return _ok("bus-open", f"{where} opened and closed")


def _read(path: Path) -> str | None:
    try:
        return path.read_text().strip()
    except OSError:
        return None


# --- files ---------------------------------------------------------------------------------


def check_dbc(config: ServiceConfig) -> Check:
    from vtms_ecu.canio.dbc import default_dbc_path, load_database

    try:
        db = load_database(config.dbc)
    except VtmsError as exc:
        return _fail("dbc", str(exc), EXIT_DBC)
    path = config.dbc or default_dbc_path()
    return _ok("dbc", f"{path}: {len(db.messages)} messages, contract fulfilled")


def check_inputs(config: ServiceConfig) -> Check:
    """The input map against its DBC (and the contract DBC when it names none)."""
    from vtms_ecu.canio.dbc import load_database
    from vtms_ecu.inputmap import load_input_map
    from vtms_ecu.vehicle import load_vehicle

    try:
        db = load_database(config.dbc)
    except VtmsError:
        return _warn("inputs", "not checked: the contract DBC does not load")
    try:
        torque = load_vehicle(config.vehicle).engine.max_torque_Nm
    except VtmsError:
        torque = None
    try:
        m = load_input_map(config.inputs, db, vehicle_max_torque_Nm=torque)
    except VtmsError as exc:
        return _fail("inputs", str(exc), EXIT_DBC)
    profiles = sorted({x.protection.profile for x in m.messages})
    where = m.dbc_path if m.dbc_path is not None else "the contract DBC"
    polled = f", {len(m.obd.pids)} polled PIDs" if m.obd is not None else ""  # type: ignore[attr-defined]
    return _ok(
        "inputs",
        f"{m.source}: {len(m.messages)} messages of {where}{polled}; "
        f"protection {', '.join(profiles) or 'none'}",
    )


def check_vehicle(config: ServiceConfig) -> Check:
    from vtms_ecu.vehicle import load_vehicle

    try:
        vehicle = load_vehicle(config.vehicle)
    except VtmsError as exc:
        return _fail("vehicle", str(exc), EXIT_VEHICLE)
    return _ok("vehicle", f"{vehicle.id} from {vehicle.source}, dt {vehicle.dt_s:g} s")


def state_directory(config: ServiceConfig, environ: dict[str, str] | None = None) -> Path | None:
    """Where the state goes: the state file's folder, else systemd's $STATE_DIRECTORY."""
    if config.state_file is not None:
        return config.state_file.parent
    env = os.environ if environ is None else environ
    first = env.get("STATE_DIRECTORY", "").split(":")[0]
    return Path(first) if first else None


def check_state_dir(config: ServiceConfig, environ: dict[str, str] | None = None) -> Check:
    name = "state-dir"
    folder = state_directory(config, environ)
    if folder is None:
        return _ok(name, "no state_file configured: persistence off (cold starts)")
    if not folder.is_dir():
        detail = f"{folder} does not exist (StateDirectory= creates it under systemd)"
        return _fail(name, detail, EXIT_STATE_DIR)
    try:
        fd, probe = tempfile.mkstemp(prefix=".doctor-", dir=folder)
        try:
            os.write(fd, b"vtms-ecu doctor\n")
            os.fsync(fd)
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as exc:
        return _fail(name, f"{folder} is not writable ({exc.strerror or exc})", EXIT_STATE_DIR)
    state = config.state_file
    if state is not None and state.exists():
        try:
            with state.open("rb") as f:
                f.read(1)
        except OSError as exc:
            return _fail(name, f"{state} is unreadable ({exc.strerror or exc})", EXIT_STATE_DIR)
        return _ok(name, f"{folder} is writable; {state.name} present")
    return _ok(name, f"{folder} is writable")


# --- the clock -----------------------------------------------------------------------------


def check_clock(
    config: ServiceConfig,
    now_s: float | None = None,
    monotonic_resolution_s: float | None = None,
) -> list[Check]:
    now = time.time() if now_s is None else now_s
    shown = datetime.fromtimestamp(now, tz=timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")
    if not CLOCK_FLOOR_S <= now <= CLOCK_CEILING_S:
        detail = f"wall clock says {shown}: not set (no RTC, no NTP yet?)"
        return [_fail("clock", detail, EXIT_CLOCK)]
    state = config.state_file
    if state is not None and state.exists():
        saved = state.stat().st_mtime
        if saved > now + STATE_MTIME_SLACK_S:
            detail = f"wall clock {shown} is {saved - now:.0f} s behind the state file's last save"
            return [_fail("clock", detail, EXIT_CLOCK)]
    t0 = time.monotonic_ns()
    if not any(time.monotonic_ns() > t0 for _ in range(1_000_000)):
        return [_fail("clock", "the monotonic clock does not advance", EXIT_CLOCK)]
    resolution = (
        time.get_clock_info("monotonic").resolution
        if monotonic_resolution_s is None
        else monotonic_resolution_s
    )
    if resolution > MONOTONIC_RESOLUTION_MAX_S:
        detail = f"monotonic clock resolution {resolution:g} s, coarser than 1 ms"
        return [_fail("clock", detail, EXIT_CLOCK)]
    checks = [_ok("clock", f"wall clock {shown}, monotonic resolution {resolution:g} s")]
    synced = kernel_clock_synchronized()
    if synced is False:
        checks.append(_warn("ntp", "the kernel says the clock is not synchronised (NTP)"))
    elif synced is True:
        checks.append(_ok("ntp", "the kernel says the clock is synchronised"))
    return checks


def kernel_clock_synchronized() -> bool | None:
    """adjtimex(2) in read-only mode: TIME_ERROR (5) means unsynchronised; None if unknown."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        buf = ctypes.create_string_buffer(512)  # >= sizeof(struct timex); modes = 0: read only
        state = libc.adjtimex(buf)
    except (OSError, AttributeError):
        return None
    if state < 0:
        return None
    return state != 5


# --- the command ---------------------------------------------------------------------------


def run_checks(config: ServiceConfig) -> list[Check]:
    return [
        *check_interface(config),
        check_dbc(config),
        check_inputs(config),
        check_vehicle(config),
        check_state_dir(config),
        *check_clock(config),
    ]


def exit_code(checks: list[Check]) -> int:
    failed = [c.code for c in checks if c.status == "fail"]
    return min(failed) if failed else EXIT_OK


def run(args: argparse.Namespace) -> int:
    from vtms_ecu.service.lean import import_can_lean

    import_can_lean()  # python-can without its MF4 extras: doctor loads what the daemon loads
    try:
        overrides = parse_overrides(args.set)
        if args.inputs:
            overrides["inputs"] = args.inputs
        config = load_config(args.config, cli=overrides)
    except VtmsError as exc:
        checks = [_fail("config", str(exc), EXIT_CONFIG)]
    else:
        where = f"file {args.config}" if args.config else "no config file"
        checks = [_ok("config", f"{where}; {config.interface}:{config.channel}")]
        checks += run_checks(config)
    code = exit_code(checks)
    if args.json:
        print(json.dumps({"exit_code": code, "checks": [asdict(c) for c in checks]}, indent=2))
        return code
    for c in checks:
        print(f"{c.status.upper() if c.status == 'fail' else c.status:<5} {c.name:<10} {c.detail}")
    failures = sum(c.status == "fail" for c in checks)
    print(
        f"doctor: {failures} failure(s), exit {code}" if failures else "doctor: all checks passed"
    )
    return code
