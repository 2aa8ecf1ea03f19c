"""`vtms-ecu state show|reset [--state-file PATH]`: inspect or forget the stored model state."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from vtms_ecu.config import load_config
from vtms_ecu.errors import ConfigError
from vtms_ecu.model.params import NODES

ZERO_DEGC_K = 273.15


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("state", help="show or reset the stored model state (warm start)")
    p.add_argument("action", choices=("show", "reset"))
    p.add_argument("--state-file", type=Path, help="default: state_file of the configuration")
    p.add_argument("--config", type=Path, help="service configuration (TOML)")
    p.add_argument("--vehicle", type=Path, help="vehicle file the state must belong to")
    p.add_argument("--json", action="store_true", help="show: print one JSON object")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config, cli={"state_file": args.state_file, "vehicle": args.vehicle})
    if cfg.state_file is None:
        raise ConfigError("no state file: give --state-file or set state_file in the configuration")
    if args.action == "reset":
        return _reset(cfg.state_file)
    return _show(cfg.state_file, cfg.vehicle, args.json)


def _reset(path: Path) -> int:
    from vtms_ecu.persistence.store import remove_stale_temporaries

    try:
        path.unlink()
    except FileNotFoundError:
        print(f"{path}: no stored state (nothing to reset)")
        return 0
    except OSError as exc:
        raise ConfigError(f"state file {path}: cannot remove ({exc.strerror or exc})") from exc
    remove_stale_temporaries(path.parent)
    print(f"{path}: removed; the next start is a cold start")
    return 0


def _show(path: Path, vehicle_path: Path | None, as_json: bool) -> int:
    from vtms_ecu.model.cooldown import CoolDown
    from vtms_ecu.model.network import Model
    from vtms_ecu.persistence.fileformat import utc_text
    from vtms_ecu.persistence.store import read_state
    from vtms_ecu.vehicle import load_vehicle

    vehicle = load_vehicle(vehicle_path)
    now_ns = time.time_ns()
    d = read_state(path, vehicle_id=vehicle.id, vehicle_digest=vehicle.digest, now_wall_ns=now_ns)
    out: dict[str, object] = {"path": str(path), "verdict": d.status.value, "reason": d.reason}
    s = d.stored
    if s is not None:
        age_s = max(s.age_s(now_ns), 0.0)
        now = CoolDown(Model(vehicle.thermal)).propagate(s.state, age_s, s.temp_ambient_K)
        out.update(
            saved_utc=utc_text(s.saved_wall_time_ns),
            age_s=round(age_s, 3),
            sequence=s.sequence,
            vehicle={"id": s.vehicle_id, "digest": s.vehicle_digest},
            ambient_degC=_degc(s.temp_ambient_K),
            thermostat={"pellet_degC": _degc(s.state.pellet_K), "opening": s.state.opening},
            fan_on=s.state.fan_on,
            nodes_degC=_nodes_degc(s.state.temps_K.tolist()),
            now_after_cooldown_degC=_nodes_degc(now.temps_K.tolist()),
            supervision=dict(s.supervision),
        )
    if as_json:
        print(json.dumps(out, indent=1))
        return 0 if d.status.usable else 1
    print(f"{path}: {d.status.value}" + ("" if d.status.value == "ok" else f" ({d.reason})"))
    if s is not None:
        saved = utc_text(s.saved_wall_time_ns)
        print(f"  saved      {saved} ({_ago(age_s)} ago), sequence {s.sequence}")
        print(f"  vehicle    {s.vehicle_id} (file sha256 {s.vehicle_digest[:16]}...)")
        print(f"  ambient    {s.temp_ambient_K - ZERO_DEGC_K:.1f} degC at the save")
        print(
            f"  thermostat pellet {s.state.pellet_K - ZERO_DEGC_K:.1f} degC, "
            f"opening {s.state.opening:.3f}, fan {'on' if s.state.fan_on else 'off'}"
        )
        print(
            f"  {'node':15s} {'saved degC':>10s} {'now degC':>10s}  (cool-down toward that ambient)"
        )
        for i, name in enumerate(NODES):
            print(
                f"  {name:15s} {s.state.temps_K[i] - ZERO_DEGC_K:10.1f}"
                f" {now.temps_K[i] - ZERO_DEGC_K:10.1f}"
            )
    return 0 if d.status.usable else 1


def _degc(temp_K: float) -> float:
    return round(temp_K - ZERO_DEGC_K, 3)


def _nodes_degc(temps_K: list[float]) -> dict[str, float]:
    return {name: _degc(t) for name, t in zip(NODES, temps_K, strict=True)}


def _ago(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    if seconds < 172800:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86400:.1f} d"
