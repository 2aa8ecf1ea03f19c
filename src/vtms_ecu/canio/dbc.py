"""Load the DBC and check that it fulfils the vtms_ecu contract, loudly, before the loop starts.

The contract is the set of message and signal names other code relies on, the E2E header layout
(CRC in byte 0, counter in the low nibble of byte 1, classic 8-byte frames with standard IDs),
the message attributes ``GenMsgCycleTime`` and ``E2EDataID`` (distinct per message), a physical
range on every signal that the raw field can represent, value tables that agree with
:mod:`vtms_ecu.canio.faults`, and a ``NotAvailable`` raw value above the range of every sigma
in ``VirtualTempSigma``. Frame IDs are not part of the contract: they are read from the DBC.

Input messages may carry additional signals (they are decoded and passed on); output messages
may not, since the service could not fill them.
"""

from __future__ import annotations

from collections.abc import Iterable
from enum import Enum
from importlib import resources
from pathlib import Path

import cantools
from cantools.database import Database, Message, Signal

from vtms_ecu.errors import DbcError

from .faults import FaultFlag, Qualifier, ServiceMode, enum_member_name

__all__ = [
    "ATTR_CYCLE_TIME",
    "ATTR_E2E_DATA_ID",
    "CONTRACT_SIGNALS",
    "COOLANT_PUMP_MECHANICAL",
    "COOLANT_PUMP_MECHANICAL_CHOICE",
    "FRAME_LENGTH",
    "INPUT_MESSAGES",
    "NOT_AVAILABLE_CHOICE",
    "OUTPUT_MESSAGES",
    "SIGMA_SIGNALS",
    "contract_problems",
    "counter_signal_name",
    "crc_signal_name",
    "cycle_time_ns",
    "default_dbc_path",
    "e2e_data_id",
    "load_database",
    "not_available_value",
]

INPUT_MESSAGES: tuple[str, ...] = ("EngineData", "VehicleData", "CoolantData")
OUTPUT_MESSAGES: tuple[str, ...] = ("VirtualTemps", "VirtualTempStatus", "VirtualTempSigma")
#: The 1-sigma signal of each virtual temperature (VirtualTemps signal -> VirtualTempSigma's).
SIGMA_SIGNALS: dict[str, str] = {
    "StagnantCoolantTemp": "StagnantCoolantTempSigma",
    "ValveBridgeTemp": "ValveBridgeTempSigma",
    "CoolantTempEngineOutModel": "CoolantTempEngineOutModelSigma",
    "OilTempModel": "OilTempModelSigma",
}
#: Name of the raw value meaning "no value" (e.g. no sigma while the model does not run).
NOT_AVAILABLE_CHOICE = "NotAvailable"

#: The payload signals of each contract message (the E2E header signals come on top).
CONTRACT_SIGNALS: dict[str, tuple[str, ...]] = {
    "EngineData": ("EngineSpeed", "BMEP", "EngineRunning"),
    "VehicleData": ("VehicleSpeed", "AmbientTemp"),
    "CoolantData": ("CoolantTempEngineOut", "CoolantPumpDuty", "FanDuty"),
    "VirtualTemps": (
        "StagnantCoolantTemp",
        "ValveBridgeTemp",
        "CoolantTempEngineOutModel",
        "OilTempModel",
    ),
    "VirtualTempStatus": (
        "StagnantCoolantTempQual",
        "ValveBridgeTempQual",
        "CoolantTempEngineOutModelQual",
        "OilTempModelQual",
        "ServiceMode",
        "FaultFlags",
        "LoopLag",
    ),
    "VirtualTempSigma": tuple(SIGMA_SIGNALS.values()),
}

ATTR_CYCLE_TIME = "GenMsgCycleTime"
ATTR_E2E_DATA_ID = "E2EDataID"
#: Classic CAN: every contract message is 8 bytes long.
FRAME_LENGTH = 8

#: Name of the ``CoolantPumpDuty`` value meaning "no electric pump, the pump is mechanical".
COOLANT_PUMP_MECHANICAL_CHOICE = "MechanicalPump"
#: That value in DBC units (raw 255 at 0.5 %/bit), outside the 0..100 % duty range.
COOLANT_PUMP_MECHANICAL = 127.5

# Signals whose value table must name exactly the members of an enum.
_ENUM_TABLES: dict[tuple[str, str], type[Enum]] = {
    ("VirtualTempStatus", "StagnantCoolantTempQual"): Qualifier,
    ("VirtualTempStatus", "ValveBridgeTempQual"): Qualifier,
    ("VirtualTempStatus", "CoolantTempEngineOutModelQual"): Qualifier,
    ("VirtualTempStatus", "OilTempModelQual"): Qualifier,
    ("VirtualTempStatus", "ServiceMode"): ServiceMode,
}
_PROBLEM_TEXT_MAX = 300


def crc_signal_name(message_name: str) -> str:
    return f"{message_name}_CRC"


def counter_signal_name(message_name: str) -> str:
    return f"{message_name}_Counter"


def cycle_time_ns(db: Database, message_name: str) -> int:
    """The ``GenMsgCycleTime`` of a message (whole milliseconds by the contract) [ns]."""
    return int(db.get_message_by_name(message_name).cycle_time) * 1_000_000


def default_dbc_path() -> Path:
    """The DBC shipped inside the installed package."""
    return Path(str(resources.files("vtms_ecu") / "dbc" / "vtms_ecu.dbc"))


def e2e_data_id(message: Message) -> int:
    """The ``E2EDataID`` attribute of ``message``; DbcError if it is not set."""
    attributes = message.dbc.attributes if message.dbc is not None else {}
    if ATTR_E2E_DATA_ID not in attributes:
        raise DbcError(f"message {message.name} has no {ATTR_E2E_DATA_ID} attribute")
    return int(attributes[ATTR_E2E_DATA_ID].value)


def not_available_value(signal: Signal) -> float | None:
    """The physical value of ``signal``'s ``NotAvailable`` raw value, None if it has none."""
    for raw, text in (signal.choices or {}).items():
        if str(text) == NOT_AVAILABLE_CHOICE:
            return float(int(raw) * signal.scale + signal.offset)
    return None


def load_database(path: str | Path | None = None) -> Database:
    """Load and validate the DBC at ``path`` (the packaged one by default).

    Raises DbcError naming the file for a missing file, a parse error or a broken contract.
    """
    dbc_path = default_dbc_path() if path is None else Path(path)
    if not dbc_path.exists():
        raise DbcError(f"DBC file not found: {dbc_path}")
    if not dbc_path.is_file():
        raise DbcError(f"DBC path is not a file: {dbc_path}")
    try:
        db = cantools.database.load_file(dbc_path, database_format="dbc", strict=True)
    except (cantools.database.Error, OSError, ValueError) as exc:
        raise DbcError(f"cannot parse DBC file {dbc_path}: {_parse_error_text(exc)}") from exc
    problems = contract_problems(db)
    if problems:
        raise DbcError(
            f"DBC file {dbc_path} does not fulfil the vtms_ecu contract: " + "; ".join(problems)
        )
    return db


def _parse_error_text(exc: Exception) -> str:
    """A one-line reason without the binary junk a garbage file would put into it."""
    syntax = getattr(exc, "e_dbc", None)
    line, column = getattr(syntax, "line", None), getattr(syntax, "column", None)
    if line is not None and column is not None:
        return f"invalid DBC syntax at line {line}, column {column}"
    text = str(exc).encode("ascii", "backslashreplace").decode("ascii")
    return " ".join(text.split())[:_PROBLEM_TEXT_MAX]


def contract_problems(db: Database) -> list[str]:
    """Every way ``db`` breaks the contract, one short sentence each; empty if it is fine."""
    problems: list[str] = []
    data_ids: dict[int, str] = {}
    for name, payload in CONTRACT_SIGNALS.items():
        try:
            message = db.get_message_by_name(name)
        except KeyError:
            problems.append(f"missing message {name}")
            continue
        problems += _message_problems(message, payload, allow_extra=name in INPUT_MESSAGES)
        try:
            data_id = e2e_data_id(message)
        except DbcError as exc:
            problems.append(str(exc))
            continue
        if not 0 <= data_id <= 0xFFFF:
            problems.append(f"{name}: {ATTR_E2E_DATA_ID} {data_id} is not 0..65535")
        elif data_id in data_ids:
            problems.append(
                f"{name}: {ATTR_E2E_DATA_ID} {data_id} is also used by {data_ids[data_id]}"
            )
        data_ids[data_id] = name
    return problems


def _message_problems(message: Message, payload: Iterable[str], allow_extra: bool) -> list[str]:
    name = message.name
    problems: list[str] = []
    if message.is_extended_frame or message.is_fd or message.length != FRAME_LENGTH:
        problems.append(f"{name} must be a classic {FRAME_LENGTH}-byte frame with a standard ID")
    if not isinstance(message.cycle_time, int) or message.cycle_time <= 0:
        problems.append(f"{name} has no positive {ATTR_CYCLE_TIME} attribute")
    signals = {signal.name: signal for signal in message.signals}
    header = {crc_signal_name(name): (0, 8), counter_signal_name(name): (8, 4)}
    for signal_name, (start, length) in header.items():
        signal = signals.get(signal_name)
        if signal is None:
            problems.append(f"missing signal {name}.{signal_name}")
        elif (
            signal.start != start
            or signal.length != length
            or signal.byte_order != "little_endian"
            or signal.is_signed
        ):
            problems.append(
                f"{name}.{signal_name} must be unsigned little-endian at bit {start}, "
                f"{length} bits (E2E profile 1 header)"
            )
    expected = set(payload) | set(header)
    problems += [f"missing signal {name}.{s}" for s in payload if s not in signals]
    if not allow_extra:
        problems += [f"unexpected signal {name}.{s}" for s in signals if s not in expected]
    for signal in message.signals:
        problems += _range_problems(name, signal)
        table = _ENUM_TABLES.get((name, signal.name))
        if table is not None:
            problems += _table_problems(name, signal, table)
    if name == "VirtualTempStatus" and "FaultFlags" in signals:
        problems += _fault_flag_problems(name, signals["FaultFlags"])
    if name == "CoolantData" and "CoolantPumpDuty" in signals:
        problems += _pump_problems(name, signals["CoolantPumpDuty"])
    if name == "VirtualTempSigma":
        for signal_name in SIGMA_SIGNALS.values():
            if signal_name in signals:
                problems += _not_available_problems(name, signals[signal_name])
    return problems


def _raw_bounds(signal: Signal) -> tuple[int, int]:
    if signal.is_signed:
        return -(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1
    return 0, (1 << signal.length) - 1


def _range_problems(message_name: str, signal: Signal) -> list[str]:
    where = f"{message_name}.{signal.name}"
    if signal.minimum is None or signal.maximum is None:
        return [f"{where} has no physical minimum/maximum"]
    if signal.is_float or signal.scale <= 0:
        return [f"{where} must be an integer field with a positive scale"]
    if signal.minimum > signal.maximum:
        return [f"{where} has minimum {signal.minimum} above maximum {signal.maximum}"]
    raw_lo, raw_hi = _raw_bounds(signal)
    for bound in (signal.minimum, signal.maximum):
        raw = round((bound - signal.offset) / signal.scale)
        if not raw_lo <= raw <= raw_hi:
            return [f"{where}: physical bound {bound} does not fit its {signal.length}-bit field"]
    return []


def _table_problems(message_name: str, signal: Signal, table: type[Enum]) -> list[str]:
    choices = {int(raw): str(text) for raw, text in (signal.choices or {}).items()}
    wanted = {member.value: member.name for member in table}
    got = {raw: enum_member_name(text) for raw, text in choices.items()}
    if got != wanted:
        return [
            f"{message_name}.{signal.name} value table {choices} does not match "
            f"{table.__name__} {wanted}"
        ]
    return []


def _fault_flag_problems(message_name: str, signal: Signal) -> list[str]:
    need = max(int(flag) for flag in FaultFlag).bit_length()
    if signal.length < need:  # the bits above the highest fault are reserved (zero)
        return [f"{message_name}.{signal.name} must have at least {need} bits"]
    choices = {int(raw): str(text) for raw, text in (signal.choices or {}).items() if raw != 0}
    wanted = {int(flag): flag.name for flag in FaultFlag}
    got = {raw: enum_member_name(text) for raw, text in choices.items()}
    if got != wanted:
        return [f"{message_name}.{signal.name} value table {choices} does not match FaultFlag bits"]
    return []


def _pump_problems(message_name: str, signal: Signal) -> list[str]:
    for raw, text in (signal.choices or {}).items():
        if str(text) == COOLANT_PUMP_MECHANICAL_CHOICE:
            physical = int(raw) * signal.scale + signal.offset
            if abs(physical - COOLANT_PUMP_MECHANICAL) > 1e-9:
                break
            return []
    return [
        f"{message_name}.{signal.name} needs the value {COOLANT_PUMP_MECHANICAL_CHOICE} "
        f"at {COOLANT_PUMP_MECHANICAL} {signal.unit or ''}".rstrip()
    ]


def _not_available_problems(message_name: str, signal: Signal) -> list[str]:
    value = not_available_value(signal)
    maximum = signal.maximum if signal.maximum is not None else 0.0
    if value is None or not value > maximum or signal.minimum != 0 or signal.unit != "K":
        return [
            f"{message_name}.{signal.name} must be in K from 0 with a value "
            f"{NOT_AVAILABLE_CHOICE} above its maximum"
        ]
    raw_lo, raw_hi = _raw_bounds(signal)
    if not raw_lo <= round((value - signal.offset) / signal.scale) <= raw_hi:
        return [f"{message_name}.{signal.name}: {NOT_AVAILABLE_CHOICE} does not fit its field"]
    return []
