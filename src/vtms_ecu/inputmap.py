"""The input map: where each model input comes from on the vehicle's own bus.

A TOML file (reference: docs/inputs.md) names the user's DBC (any file cantools reads: .dbc,
.kcd, .sym, .arxml) and, per input, a message and signal, a small expression (BMEP from
torque, percent torque x reference torque, calculated load or mass air flow), an OBD-II PID,
or a constant. It is validated once, against the DBC, into a frozen :class:`InputMap`; every
error is one :class:`~vtms_ecu.errors.ConfigError` naming the key. Units come from the DBC's
unit strings (:func:`vtms_ecu.canio.units.si_conversion`); an unknown one is an error naming
the signal. The service's own contract is the packaged map ``vtms_ecu`` (no special case).
"""

from __future__ import annotations

import math
import os
import stat
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path

import cantools
from cantools.database import Database, Message, Signal

from vtms_ecu.canio.mapped import MessageSpec, SignalSpec, j1939_missing_from
from vtms_ecu.canio.obd import ObdSpec
from vtms_ecu.canio.protection import (
    CHECKSUMS,
    CounterSpec,
    NoProtection,
    P01Spec,
    P02Spec,
    P05Spec,
    ProtectionSpec,
    SecOcSpec,
)
from vtms_ecu.canio.units import RPM_TO_RAD_S, UnitError, si_conversion
from vtms_ecu.errors import ConfigError, DbcError
from vtms_ecu.model.fields import Table

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = [
    "DEFAULT_MAP",
    "INPUTS",
    "SCHEMA",
    "InputMap",
    "InputSpec",
    "load_input_map",
    "packaged_map_path",
    "packaged_maps",
]

SCHEMA = "vtms_ecu.inputs/1"
DEFAULT_MAP = "vtms_ecu"
_NS_PER_MS = 1_000_000

#: Input name in the map -> the SI input of the model it feeds.
INPUTS: dict[str, str] = {
    "engine_speed": "engine_speed_rad_s",
    "bmep": "bmep_Pa",
    "engine_running": "engine_running",
    "vehicle_speed": "vehicle_speed_m_s",
    "ambient": "temp_ambient_K",
    "coolant_temp": "temp_coolant_engine_out_K",
    "pump": "coolant_pump_duty",
    "fan": "fan_duty",
}

# (input, from) -> (the quantity the decoder yields, the physical quantity of its unit or
# "boolean").
_VIA: dict[tuple[str, str], tuple[str, str]] = {
    ("engine_speed", "signal"): ("engine_speed_rad_s", "angular_speed"),
    ("bmep", "signal"): ("bmep_Pa", "pressure"),
    ("bmep", "torque"): ("torque_Nm", "torque"),
    ("bmep", "percent_torque"): ("torque_fraction", "fraction"),
    ("bmep", "load"): ("load_fraction", "fraction"),
    ("bmep", "maf"): ("mdot_air_kg_s", "mass_flow"),
    ("engine_running", "signal"): ("engine_running", "boolean"),
    ("vehicle_speed", "signal"): ("vehicle_speed_m_s", "speed"),
    ("ambient", "signal"): ("temp_ambient_K", "temperature"),
    ("coolant_temp", "signal"): ("temp_coolant_engine_out_K", "temperature"),
    ("pump", "signal"): ("coolant_pump_duty", "fraction"),
    ("fan", "signal"): ("fan_duty", "fraction"),
}
_REFERENCE_TORQUE = "reference_torque_Nm"
#: The DBC value name that means "no electric pump" (the contract's CoolantPumpDuty).
_MECHANICAL_CHOICE = "MechanicalPump"
#: Default engine speed above which a running engine is assumed (starter speeds are ~200-300).
DEFAULT_RUNNING_MIN_RPM = 400.0
_PROFILES = ("none", "e2e-p01", "e2e-p02", "e2e-p05", "counter", "secoc")


@dataclass(frozen=True)
class InputSpec:
    """Where one model input comes from.

    ``via`` is "signal", "torque", "percent_torque", "load", "maf", "engine_speed" (running
    derived from the engine speed) or "constant". ``source`` is the message (or OBD PID
    source) whose frames carry it; None for a constant.
    """

    name: str
    quantity: str
    via: str
    source: str | None = None
    decoded: str | None = None  # the quantity the decoder yields for it
    constant: float | bool | None = None
    reference_source: str | None = None  # the message carrying the reference torque
    reference_torque_Nm: float | None = None  # fixed, or until the reference message came
    running_min_speed_rad_s: float = DEFAULT_RUNNING_MIN_RPM * RPM_TO_RAD_S


@dataclass(frozen=True, eq=False)
class InputMap:
    """A validated input map (see the module docstring); build it with :func:`load_input_map`."""

    source: str
    dbc_path: Path | None  # None: the service's own DBC
    db: Database = field(repr=False)
    messages: tuple[MessageSpec, ...]
    inputs: Mapping[str, InputSpec]
    obd: ObdSpec | None = None  # when inputs are polled (OBD-II)

    def input(self, name: str) -> InputSpec:
        return self.inputs[name]

    def sources(self) -> dict[str, tuple[str, ...]]:
        """Source (message or OBD PID) -> the SI inputs it carries, for the supervision."""
        out: dict[str, list[str]] = {}
        for spec in self.inputs.values():
            if spec.source is not None:
                out.setdefault(spec.source, []).append(spec.quantity)
        return {name: tuple(q) for name, q in out.items()}

    def message(self, name: str) -> MessageSpec:
        return next(m for m in self.messages if m.name == name)


def packaged_maps() -> list[str]:
    """The names of the maps that ship with the package (``--inputs NAME``)."""
    folder = resources.files("vtms_ecu") / "maps"
    return sorted(
        p.name.removesuffix(".toml") for p in folder.iterdir() if p.name.endswith(".toml")
    )  # type: ignore[attr-defined]


def packaged_map_path(name: str = DEFAULT_MAP) -> Path:
    return Path(str(resources.files("vtms_ecu") / "maps" / f"{name}.toml"))


def _resolve(path: str | Path | None) -> Path:
    if path is None:
        return packaged_map_path()
    p = Path(path)
    if not p.exists() and p.suffix == "" and p.name in packaged_maps():
        return packaged_map_path(p.name)
    return p


def load_input_map(
    path: str | Path | None = None,
    db: Database | None = None,
    *,
    vehicle_max_torque_Nm: float | None = None,
) -> InputMap:
    """Read and validate the map at ``path`` (a file, or a packaged map's name; None: the
    service's own contract). ``db`` is the service's DBC, used when the map names none."""
    p = _resolve(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        known = ", ".join(packaged_maps())
        raise ConfigError(f"input map {p}: no such file (packaged maps: {known})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"input map {p}: cannot read ({exc})") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"input map {p}: not valid TOML ({exc})") from exc
    try:
        return _parse(data, p, db, vehicle_max_torque_Nm)
    except ConfigError as exc:
        raise ConfigError(f"input map {p}: {exc}") from exc


def load_user_dbc(path: Path) -> Database:
    """Any database file cantools reads, by suffix; DbcError with a one-line reason."""
    if not path.is_file():
        raise DbcError(f"database file not found: {path}")
    try:
        return cantools.database.load_file(path, strict=True)
    except (cantools.database.Error, OSError, ValueError, KeyError) as exc:
        reason = " ".join(str(exc).split())[:300] or type(exc).__name__
        raise DbcError(f"cannot load database file {path}: {reason}") from exc


def _parse(
    data: dict[str, object], path: Path, service_db: Database | None, max_torque: float | None
) -> InputMap:
    root = Table(data, "")
    schema = root.string("schema")
    if schema != SCHEMA:
        raise ConfigError(f"schema: {schema!r} is not supported (expected {SCHEMA!r})")
    root.string("description", default="-")
    dbc_path: Path | None = None
    if root.has("dbc"):
        dbc_path = Path(root.string("dbc")).expanduser()
        if not dbc_path.is_absolute():
            dbc_path = path.parent / dbc_path
        try:
            db = load_user_dbc(dbc_path)
        except DbcError as exc:
            raise ConfigError(f"dbc: {exc}") from exc
    elif service_db is not None:
        db = service_db
    else:
        from vtms_ecu.canio.dbc import load_database

        db = load_database()
    msg_tables = root.optional_table("messages")
    obd = None
    if root.has("obd"):
        from vtms_ecu.canio.obd import parse_obd

        obd = parse_obd(root.table("obd"))
    inputs_table = root.table("inputs")
    unknown = sorted(set(inputs_table.keys()) - set(INPUTS))
    if unknown:
        raise ConfigError(f"inputs.{unknown[0]}: unknown input (inputs: {', '.join(INPUTS)})")
    fields: dict[str, list[SignalSpec]] = {}
    inputs: dict[str, InputSpec] = {}
    pids: list[int] = []
    for name in INPUTS:
        if not inputs_table.has(name):
            raise ConfigError(f"inputs.{name}: missing (every input needs a source or a value)")
        inputs[name] = _input(name, inputs_table.table(name), db, fields, obd, max_torque, pids)
    inputs_table.finish()
    if obd is not None:
        if not pids:
            raise ConfigError("obd: no input names a pid")
        obd = replace(obd, pids=tuple(pids))
    running = inputs["engine_running"]
    if running.via == "engine_speed":  # it comes with the engine speed
        speed = inputs["engine_speed"]
        if speed.source is None:
            raise ConfigError("inputs.engine_running.from: the engine speed has no source")
        inputs["engine_running"] = replace(running, source=speed.source)
    messages = tuple(_message(db, name, fields[name], msg_tables) for name in fields)
    if msg_tables is not None:
        extra = sorted(set(msg_tables.keys()) - set(fields))
        if extra:
            raise ConfigError(f"messages.{extra[0]}: no input uses this message")
        msg_tables.finish(ignore=tuple(fields))
    root.finish()
    return InputMap(str(path), dbc_path, db, messages, inputs, obd)


def _db_message(db: Database, name: str, where: str) -> Message:
    try:
        return db.get_message_by_name(name)
    except KeyError:
        names = ", ".join(sorted(m.name for m in db.messages)[:20])
        raise ConfigError(f"{where}: the DBC has no message {name!r} (messages: {names})") from None


def _db_signal(message: Message, name: str, where: str) -> Signal:
    try:
        return message.get_signal_by_name(name)
    except KeyError:
        names = ", ".join(s.name for s in message.signals)
        raise ConfigError(
            f"{where}: message {message.name} has no signal {name!r} (signals: {names})"
        ) from None


def _field(
    t: Table,
    db: Database,
    quantity: str,
    physical: str,
    fields: dict[str, list[SignalSpec]],
) -> str:
    """Read ``message``/``signal``/``unit`` of ``t``, add the field; returns the message name."""
    message = _db_message(db, t.string("message"), t.path("message"))
    signal = _db_signal(message, t.string("signal"), t.path("signal"))
    where = f"{t.path('signal')} ({message.name}.{signal.name})"
    unit = t.string("unit", default=signal.unit or "")
    factor, si_offset = 1.0, 0.0
    if physical != "boolean":
        if not unit:
            raise ConfigError(f'{where}: the DBC gives no unit; say which with unit = "..."')
        try:
            factor, si_offset = si_conversion(unit, physical)
        except UnitError as exc:
            raise ConfigError(f"{where}: {exc}") from None
    scale = float(signal.scale) if signal.scale is not None else 1.0
    offset = float(signal.offset) if signal.offset is not None else 0.0
    missing = None
    if message.protocol == "j1939" or t.boolean("j1939", default=False):
        missing = j1939_missing_from(signal.length) if not signal.is_signed else None
    none_raw = None
    for raw, text in (signal.choices or {}).items():
        if str(text) == _MECHANICAL_CHOICE:
            none_raw = int(raw)
    spec = SignalSpec(
        quantity=quantity,
        signal=signal.name,
        scale=scale,
        offset=offset,
        si_factor=factor,
        si_offset=si_offset,
        boolean=physical == "boolean",
        missing_from_raw=missing,
        none_raw=none_raw,
    )
    existing = fields.setdefault(message.name, [])
    if any(f.quantity == quantity for f in existing):
        raise ConfigError(f"{where}: {quantity} is mapped twice in {message.name}")
    existing.append(spec)
    return str(message.name)


def _input(
    name: str,
    t: Table,
    db: Database,
    fields: dict[str, list[SignalSpec]],
    obd: object | None,
    max_torque: float | None,
    pids: list[int],
) -> InputSpec:
    quantity = INPUTS[name]
    constant = _constant(name, t)
    if constant is not None:
        t.finish()
        return InputSpec(name, quantity, "constant", constant=constant[0])
    via = t.string("from", default="signal")
    if name == "engine_running" and via == "engine_speed":
        min_rpm = t.number("min_rpm", 0.0, 5000.0, default=DEFAULT_RUNNING_MIN_RPM)
        t.finish()
        return InputSpec(name, quantity, via, running_min_speed_rad_s=min_rpm * RPM_TO_RAD_S)
    key = (name, via)
    if key not in _VIA:
        choices = sorted({v for (n, v) in _VIA if n == name} | _extra_via(name))
        raise ConfigError(f"{t.path('from')}: {via!r} is not one of {', '.join(choices)}")
    decoded, physical = _VIA[key]
    if t.has("pid"):
        if obd is None:
            raise ConfigError(f"{t.path('pid')}: a PID needs an [obd] table")
        from vtms_ecu.canio.obd import obd_input, source_name

        pid = obd_input(t, decoded)
        if pid not in pids:
            pids.append(pid)
        source = source_name(pid)
        t.finish()
        return InputSpec(name, quantity, via, source=source, decoded=decoded)
    source = _field(t, db, decoded, physical, fields)
    spec = InputSpec(name, quantity, via, source=source, decoded=decoded)
    if via == "percent_torque":
        ref_source = None
        if t.has("reference_torque"):
            ref = t.table("reference_torque")
            ref_source = _field(ref, db, _REFERENCE_TORQUE, "torque", fields)
            ref.finish()
        fixed = t.number("reference_torque_Nm", 1.0, 1.0e5, default=max_torque or math.nan)
        if ref_source is None and not math.isfinite(fixed):
            raise ConfigError(
                f"{t.path('reference_torque')}: missing (a message and signal, or "
                "reference_torque_Nm; the vehicle file's max_torque_Nm when one is loaded)"
            )
        spec = InputSpec(
            name,
            quantity,
            via,
            source=source,
            decoded=decoded,
            reference_source=ref_source,
            reference_torque_Nm=fixed if math.isfinite(fixed) else None,
        )
    t.finish(ignore=("j1939",))
    return spec


def _extra_via(name: str) -> set[str]:
    return {"engine_speed"} if name == "engine_running" else set()


def _constant(name: str, t: Table) -> tuple[float | bool | None] | None:
    """A constant input: ``mechanical = true`` (pump), ``constant_pct`` (pump, fan) or
    ``constant_degC`` (ambient); None if ``t`` names a source instead."""
    if name == "pump" and t.has("mechanical"):
        if not t.boolean("mechanical"):
            raise ConfigError(f"{t.path('mechanical')}: false says nothing; give a signal")
        return (None,)
    if name in ("pump", "fan") and t.has("constant_pct"):
        return (t.number("constant_pct", 0.0, 100.0) / 100.0,)
    if name == "ambient" and t.has("constant_degC"):
        return (t.number("constant_degC", -40.0, 60.0) + 273.15,)
    return None


def _message(
    db: Database,
    name: str,
    fields: list[SignalSpec],
    tables: Table | None,
) -> MessageSpec:
    message = db.get_message_by_name(name)
    where = f"messages.{name}"
    t = tables.table(name) if tables is not None and tables.has(name) else Table({}, where)
    j1939 = t.boolean("j1939", default=message.protocol == "j1939")
    if j1939 and not message.is_extended_frame:
        raise ConfigError(f"{where}.j1939: {name} has an 11-bit ID; J1939 needs 29-bit IDs")
    source_address = t.integer("source_address", 0, 253, default=-1) if j1939 else -1
    cycle_ms = float(message.cycle_time) if message.cycle_time else None
    if t.has("cycle_time_ms"):
        cycle_ms = t.number("cycle_time_ms", 1.0, 60_000.0)
    timeout_ns = None
    if t.has("timeout_ms"):
        timeout_ns = round(t.number("timeout_ms", 1.0, 600_000.0) * _NS_PER_MS)
    elif not cycle_ms:
        raise ConfigError(
            f"{where}: the DBC gives {name} no cycle time (GenMsgCycleTime); "
            "give cycle_time_ms or timeout_ms"
        )
    protection = _protection(t, message)
    t.finish()
    return MessageSpec(
        name=name,
        frame_id=int(message.frame_id),
        is_extended=bool(message.is_extended_frame),
        length=int(message.length),
        protection=protection,
        signals=tuple(fields),
        cycle_time_ns=round(cycle_ms * _NS_PER_MS) if cycle_ms else None,
        timeout_ns=timeout_ns,
        j1939=j1939,
        source_address=None if source_address < 0 else source_address,
    )


def _dbc_data_id(message: Message) -> int | None:
    attributes = message.dbc.attributes if message.dbc is not None else {}
    attr = attributes.get("E2EDataID")
    return int(attr.value) if attr is not None else None


def _protection(t: Table, message: Message) -> ProtectionSpec:
    profile = t.string("protection", _PROFILES, default="none")
    where = t.path("protection")
    max_delta = t.integer("max_delta_counter", 1, 14, default=2)
    if profile == "none":
        return NoProtection()
    if profile in ("e2e-p01", "e2e-p05", "secoc"):
        default_id = _dbc_data_id(message)
        if not t.has("data_id") and default_id is None:
            raise ConfigError(
                f"{t.path('data_id')}: missing ({profile} needs a data ID; the DBC has no "
                f"E2EDataID attribute on {message.name})"
            )
        data_id = t.integer("data_id", 0, 0xFFFF, default=default_id if default_id else 0)
    if profile == "e2e-p01":
        if not 2 <= message.length <= 30:
            raise ConfigError(
                f"{where}: profile 1 protects 2..30 bytes, {message.name} has {message.length}"
            )
        return P01Spec(data_id, max_delta)
    if profile == "e2e-p02":
        ids = t.numbers("data_id_list", 0, 255, length=16)
        if any(x != int(x) for x in ids):
            raise ConfigError(f"{t.path('data_id_list')}: expected 16 integers 0..255")
        return P02Spec(tuple(int(x) for x in ids), max_delta)
    if profile == "e2e-p05":
        offset = t.integer("offset_bytes", 0, max(message.length - 3, 0), default=0)
        if message.length < 3:
            raise ConfigError(
                f"{where}: profile 5 needs 3 header bytes, {message.name} has {message.length}"
            )
        return P05Spec(data_id, offset, max(1, min(max_delta, 255)))
    if profile == "counter":
        return _counter(t, message, max_delta)
    return _secoc(t, message, data_id)


def _counter(t: Table, message: Message, max_delta: int) -> CounterSpec:
    counter = checksum = algorithm = None
    bits, byte = 4, 0
    if t.has("counter_signal"):
        signal = _db_signal(message, t.string("counter_signal"), t.path("counter_signal"))
        if signal.is_signed or not 2 <= signal.length <= 8:
            raise ConfigError(f"{t.path('counter_signal')}: a counter is unsigned, 2..8 bits")
        counter, bits = signal.name, signal.length
        if max_delta >= 1 << bits:
            raise ConfigError(f"{t.path('max_delta_counter')}: {max_delta} >= 2**{bits}")
    if t.has("checksum_signal"):
        signal = _db_signal(message, t.string("checksum_signal"), t.path("checksum_signal"))
        aligned = signal.start % 8 == (0 if signal.byte_order == "little_endian" else 7)
        if signal.length != 8 or not aligned:
            raise ConfigError(f"{t.path('checksum_signal')}: a checksum is one whole byte")
        checksum, byte = signal.name, signal.start // 8
        algorithm = t.string("checksum", tuple(CHECKSUMS))
    if counter is None and checksum is None:
        raise ConfigError(
            f"{t.path('protection')}: counter needs counter_signal and/or checksum_signal"
        )
    return CounterSpec(int(message.frame_id), counter, bits, checksum, byte, algorithm, max_delta)


def _secoc(t: Table, message: Message, data_id: int) -> SecOcSpec:
    if not t.has("key_file"):
        raise ConfigError(f"{t.path('key_file')}: missing (profile secoc needs a key)")
    key = read_key_file(Path(t.string("key_file")).expanduser(), t.path("key_file"))
    fv_bits = t.integer("freshness_bits", 8, 64, default=8)
    mac_bits = t.integer("mac_bits", 24, 128, default=24)
    if fv_bits % 8 or mac_bits % 8:
        raise ConfigError(
            f"{t.path('freshness_bits')}: freshness_bits and mac_bits are whole bytes"
        )
    if message.length - fv_bits // 8 - mac_bits // 8 < 1:
        raise ConfigError(
            f"{t.path('mac_bits')}: {message.name} ({message.length} bytes) has no room left for "
            f"data after {fv_bits // 8} freshness and {mac_bits // 8} MAC bytes"
        )
    start, fv_file = 0, None
    if t.has("freshness_file"):
        fv_file = Path(t.string("freshness_file")).expanduser()
        start = read_freshness(fv_file, t.path("freshness_file"))
    try:
        import cryptography  # noqa: F401
    except ImportError:
        raise ConfigError(
            f"{t.path('protection')}: secoc needs the cryptography package "
            "(pip install 'vtms-ecu[secoc]')"
        ) from None
    return SecOcSpec(data_id, key, fv_bits, mac_bits, start, fv_file)


def read_key_file(path: Path, where: str) -> bytes:
    """An AES key (16, 24 or 32 bytes; raw or hex text) from a file only its owner may read."""
    try:
        st = path.stat()
    except OSError as exc:
        raise ConfigError(f"{where}: {path}: cannot read ({exc.strerror or exc})") from None
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ConfigError(
            f"{where}: {path} is accessible to others (mode {stat.S_IMODE(st.st_mode):03o}); "
            f"chmod 600 it"
        )
    if hasattr(os, "geteuid") and st.st_uid != os.geteuid():
        raise ConfigError(f"{where}: {path} belongs to another user (uid {st.st_uid})")
    try:
        content = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{where}: {path}: cannot read ({exc.strerror or exc})") from None
    text = content.strip()
    key = content
    if len(text) in (32, 48, 64):
        try:
            key = bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            key = content
    if len(key) not in (16, 24, 32):
        raise ConfigError(f"{where}: {path} holds no AES key (16, 24 or 32 bytes, or their hex)")
    return key


def read_freshness(path: Path, where: str) -> int:
    """The highest accepted freshness value saved in ``path`` (0 if the file does not exist)."""
    try:
        text = path.read_text(encoding="ascii").strip()
    except FileNotFoundError:
        return 0
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{where}: {path}: cannot read ({exc})") from None
    if not text.isdigit():
        raise ConfigError(f"{where}: {path} holds no freshness value (a decimal integer)")
    return int(text)
