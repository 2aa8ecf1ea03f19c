"""The vehicle simulator and the embedded demo (both on simulated time)."""

from __future__ import annotations

import can
import pytest
from service_frames import MS

from vtms_ecu.canio.dbc import INPUT_MESSAGES, OUTPUT_MESSAGES, e2e_data_id
from vtms_ecu.canio.e2e import E2EChecker, E2EStatus
from vtms_ecu.cli.main import main
from vtms_ecu.service.demo import run_demo
from vtms_ecu.service.vehicle_sim import VehicleSim

S = 1000 * MS


def _frames(sim: VehicleSim, t1_ns: int):
    out = []
    while sim.next_ns() < t1_ns:
        t = sim.next_ns()
        out += [(t, f) for f in sim.frames_due(t)]
    return out


def test_vehicle_frames_at_their_cycle_times_with_valid_e2e(db, vehicle) -> None:
    sim = VehicleSim(db, vehicle, "nedc")
    frames = _frames(sim, 2 * S)
    for name in INPUT_MESSAGES:
        message = db.get_message_by_name(name)
        times = [t for t, f in frames if f.arbitration_id == message.frame_id]
        cycle = message.cycle_time * MS
        assert times == list(range(0, 2 * S, cycle))
        checker = E2EChecker(e2e_data_id(message), 8)
        statuses = [
            checker.check(f.data) for t, f in frames if f.arbitration_id == message.frame_id
        ]
        assert set(statuses) == {E2EStatus.INITIAL, E2EStatus.OK}


def test_vehicle_follows_the_cycle_and_warms_the_plant(db, vehicle) -> None:
    sim = VehicleSim(db, vehicle, "constant:100:600", ambient_K=273.15, speed=10.0)
    frames = _frames(sim, 60 * S)  # 60 s of frames = 600 s of the cycle
    engine = db.get_message_by_name("EngineData")
    vdata = db.get_message_by_name("VehicleData")
    last_v = [f for _, f in frames if f.arbitration_id == vdata.frame_id][-1]
    decoded = vdata.decode(last_v.data)
    assert decoded["VehicleSpeed"] == pytest.approx(100.0, abs=0.01)
    assert decoded["AmbientTemp"] == pytest.approx(0.0, abs=0.1)
    last_e = engine.decode([f for _, f in frames if f.arbitration_id == engine.frame_id][-1].data)
    assert last_e["EngineSpeed"] > 1000
    assert sim.temp_coolant_K > 273.15 + 40  # ten minutes at 100 km/h from 0 degC
    assert sim.finished(60 * S)


def test_looping_vehicle_starts_the_cycle_again(db, vehicle) -> None:
    sim = VehicleSim(db, vehicle, "constant:50:20", loop=True)
    assert sim.duration_s == pytest.approx(20.0)
    assert sim.cycle_time_s(22 * S) == pytest.approx(2.0)
    assert not sim.finished(100 * S)


def test_demo_runs_the_daemon_on_the_virtual_bus(db, vehicle) -> None:
    views = []
    summary = run_demo(db, vehicle, speed=0, duration_s=120, view_every_s=30, on_view=views.append)
    assert [round(v.t_s) for v in views] == [0, 30, 60, 90, 120]
    assert summary.frames_in == 50 * 120 + 2 * 10 * 120 + 3  # the frames at 120 s come too
    assert summary.frames_rejected == 0
    assert summary.deadline_misses == 0
    assert summary.frames_out == len(OUTPUT_MESSAGES) * 1201  # ticks at 0, 0.1, ..., 120 s
    # Degraded for a moment at each hybrid engine stop (EngineRunning = 0 while the crankshaft
    # still spins down above the stopped-engine speed: the supervision takes it as running).
    assert summary.mode_share["normal"] > 0.9
    assert summary.mode_share["fallback"] == 0.0
    # The model follows the plant (the same model, fed through CAN's quantisation): 0.5 K.
    assert summary.coolant_model_error_max_K < 0.5
    assert summary.final_degC["ValveBridgeTemp"] > summary.final_degC["StagnantCoolantTemp"]
    assert views[-1].status["ServiceMode"] == 1


def test_demo_command_without_a_terminal_prints_lines_and_summary(capsys) -> None:
    assert main(["demo", "--speed", "0", "--duration", "130"]) == 0
    out = capsys.readouterr().out
    lines = [line for line in out.splitlines() if line.startswith("t=")]
    assert len(lines) == 3  # at 0, 60 and 120 s
    assert "mode=Normal" in lines[-1]
    assert "demo finished: nedc, 130 s simulated" in out
    assert "valve bridge" in out


def test_vehicle_command_sends_the_inputs(db) -> None:
    with can.Bus(interface="virtual", channel="vtms-vehicle-cli") as listener:
        assert main(["vehicle", "--interface", "virtual", "--channel", "vtms-vehicle-cli",
                     "--duration", "0.25"]) == 0  # fmt: skip
        ids = set()
        while (msg := listener.recv(0.0)) is not None:
            ids.add(msg.arbitration_id)
    # All three input messages are due at t = 0; EngineData again every 20 ms.
    assert ids == {db.get_message_by_name(n).frame_id for n in INPUT_MESSAGES}


def test_vehicle_command_refuses_a_bad_speed(capsys) -> None:
    assert main(["vehicle", "--interface", "virtual", "--speed", "0"]) == 2
    assert capsys.readouterr().err.startswith("error: --speed")
