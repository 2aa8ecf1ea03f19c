"""Supervisor rules one by one, on a fake time line (no bus, no model)."""

from __future__ import annotations

import math

import pytest
from sv_harness import FALLBACK_BMEP, FALLBACK_SPEED, MS, Harness, S, make_supervisor

from vtms_ecu.canio.faults import FaultFlag, Qualifier, ServiceMode
from vtms_ecu.supervision.model_monitor import ModelCheck
from vtms_ecu.supervision.supervisor import Qualifiers

F = FaultFlag


def warm(h: Harness, seconds: float = 3.0) -> None:
    h.run(seconds)
    assert h.last.mode is ServiceMode.NORMAL, h.last


def test_init_until_every_message_was_seen_then_normal(harness: Harness) -> None:
    harness.mute.add("CoolantData")
    first = harness.run(0.5)
    assert all(v.mode is ServiceMode.INIT for v in first)
    assert first[-1].qualifiers.valve_bridge is Qualifier.NOT_AVAILABLE
    harness.mute.clear()
    verdicts = harness.run(1.0)
    starts = [v for v in [*first, *verdicts] if v.start_model]
    assert len(starts) == 1
    assert starts[0].initial_temp_K == pytest.approx(358.15)  # the measured coolant
    assert harness.last.mode is ServiceMode.NORMAL
    assert harness.last.faults == F(0)
    q = harness.last.qualifiers
    published = (q.stagnant_coolant, q.valve_bridge, q.coolant_engine_out_model)
    assert published == (Qualifier.VALID,) * 3
    assert harness.last.measurement_K == pytest.approx(358.15)


def test_init_waits_briefly_for_the_other_inputs_then_substitutes() -> None:
    h = Harness(make_supervisor(), mute={"VehicleData"})
    h.run(0.6)  # the coolant confirmed by its second frame at 0.2 s: 0.5 s for the others
    assert h.last.mode is ServiceMode.INIT
    assert "VehicleData" in h.sup.start_waiting_for(h.t_ns)
    h.run(0.1)
    assert h.last.mode is ServiceMode.DEGRADED
    assert h.last.inputs["vehicle_speed_m_s"] == 0.0  # no ram air: the conservative side
    assert h.last.inputs["temp_ambient_K"] == pytest.approx(313.15)  # never seen: hot default
    assert [v.t_ns for v in h.history if v.start_model] == [700 * MS]
    h.run(0.6)
    assert h.last.faults & F.VEHICLE_DATA_TIMEOUT


def test_no_start_without_a_plausible_coolant_however_long() -> None:
    h = Harness(make_supervisor(), mute={"CoolantData"})
    h.run(60.0)  # every other input there, for a minute
    assert all(v.mode is ServiceMode.INIT and not v.start_model for v in h.history)
    assert all(v.qualifiers == Qualifiers.all(Qualifier.NOT_AVAILABLE) for v in h.history)
    assert "no frame yet" in h.sup.start_waiting_for(h.t_ns)
    h.mute.clear()
    h.run(0.3)
    starts = [v for v in h.history if v.start_model]
    # The first frame at 60.1 s, confirmed by the second at 60.2 s.
    assert len(starts) == 1 and starts[0].t_ns == 60_200 * MS
    assert starts[0].initial_temp_K == pytest.approx(358.15)


@pytest.mark.parametrize("reading_K", [450.0, 200.0, math.nan])
def test_an_implausible_first_coolant_does_not_start_the_model(reading_K: float) -> None:
    h = Harness(make_supervisor())
    h.values["CoolantData"]["temp_coolant_engine_out_K"] = reading_K
    h.run(3.0)
    assert all(v.mode is ServiceMode.INIT for v in h.history)
    assert "outside" in h.sup.start_waiting_for(h.t_ns)
    h.values["CoolantData"]["temp_coolant_engine_out_K"] = 358.15
    h.run(0.2)
    start = next(v for v in h.history if v.start_model)
    assert start.initial_temp_K == pytest.approx(358.15) and start.measurement_K is not None


def test_a_stored_state_starts_without_the_sensor_after_the_window() -> None:
    h = Harness(make_supervisor(), mute={"CoolantData"})
    h.sup.unmeasured_start = True
    h.run(0.9)
    assert h.last.mode is ServiceMode.INIT
    h.run(0.3)
    start = next(v for v in h.history if v.start_model)
    assert start.t_ns == 1100 * MS and start.measurement_K is None  # 1 s after the first tick


def test_engine_data_timeout_falls_back_to_full_load_and_recovers(harness: Harness) -> None:
    warm(harness)
    harness.mute.add("EngineData")
    verdicts = harness.run(0.4)
    detected = next(i for i, v in enumerate(verdicts) if v.faults & F.ENGINE_DATA_TIMEOUT)
    assert detected <= 2  # 10 x 20 ms = 200 ms, seen at the next 100 ms tick
    assert verdicts[detected].timed_out == ("EngineData",)
    assert all(v.timed_out == () for v in verdicts[detected + 1 :])
    v = harness.last
    assert v.mode is ServiceMode.FALLBACK
    assert v.qualifiers.valve_bridge is Qualifier.SUBSTITUTE
    assert v.inputs["engine_speed_rad_s"] == FALLBACK_SPEED
    assert v.inputs["bmep_Pa"] == FALLBACK_BMEP
    assert v.inputs["engine_running"] is True
    assert v.valve_bridge_margin_K > 0
    harness.mute.clear()
    harness.run(0.1)
    assert not harness.last.faults & F.ENGINE_DATA_TIMEOUT
    assert harness.last.inputs["engine_speed_rad_s"] == 200.0
    harness.run(1.5)
    assert harness.last.mode is ServiceMode.FALLBACK  # hysteresis: recovery_s = 2 s
    harness.run(1.0)
    assert harness.last.mode is ServiceMode.DEGRADED  # relaxing after a fallback
    harness.run(20.0)
    assert harness.last.mode is ServiceMode.NORMAL


def test_e2e_fault_after_five_rejected_frames_and_decay() -> None:
    sup = make_supervisor()
    h = Harness(sup)
    warm(h)
    t = h.t_ns
    for k in range(4):
        sup.on_frame("VehicleData", t + k * MS, False, {})
    assert not sup.on_tick(t + 5 * MS).faults & F.VEHICLE_DATA_E2E
    sup.on_frame("VehicleData", t + 6 * MS, False, {})
    assert sup.on_tick(t + 7 * MS).faults & F.VEHICLE_DATA_E2E
    for k in range(4):
        sup.on_frame("VehicleData", t + (8 + k) * MS, True, h.values["VehicleData"])
    assert sup.on_tick(t + 13 * MS).faults & F.VEHICLE_DATA_E2E  # decays one per good frame
    sup.on_frame("VehicleData", t + 14 * MS, True, h.values["VehicleData"])
    assert not sup.on_tick(t + 15 * MS).faults & F.VEHICLE_DATA_E2E


def test_rejected_frames_are_never_used(harness: Harness) -> None:
    warm(harness)
    harness.sup.on_frame("EngineData", harness.t_ns + MS, False, {"engine_speed_rad_s": 1.0})
    assert harness.sup.on_tick(harness.t_ns + 2 * MS).inputs["engine_speed_rad_s"] == 200.0


@pytest.mark.parametrize(
    ("signal", "value", "bit"),
    [
        ("bmep_Pa", 39.0e5, F.BMEP_IMPLAUSIBLE),  # inside the DBC range, beyond physics
        ("bmep_Pa", math.nan, F.BMEP_IMPLAUSIBLE),
        ("engine_speed_rad_s", math.inf, F.ENGINE_SPEED_IMPLAUSIBLE),
        ("temp_ambient_K", 350.0, F.AMBIENT_TEMP_IMPLAUSIBLE),
        ("vehicle_speed_m_s", -1.0, F.VEHICLE_SPEED_IMPLAUSIBLE),
        ("temp_coolant_engine_out_K", 430.0, F.COOLANT_SENSOR_FAULT),
    ],
)
def test_range_fault_until_an_in_range_value(
    harness: Harness, signal: str, value: float, bit: FaultFlag
) -> None:
    warm(harness)
    message = next(m for m, v in harness.values.items() if signal in v)
    good = harness.values[message][signal]
    harness.values[message][signal] = value
    harness.run(0.2)
    assert harness.last.faults & bit
    assert harness.last.inputs.get(signal, good) != value or signal not in harness.last.inputs
    assert harness.last.mode in (ServiceMode.DEGRADED, ServiceMode.FALLBACK)
    harness.values[message][signal] = good
    harness.run(0.2)
    assert not harness.last.faults & bit


def test_missing_ambient_holds_the_last_value_then_the_conservative_default() -> None:
    h = Harness(make_supervisor(ambient_hold_s=5.0))
    h.values["VehicleData"]["temp_ambient_K"] = 280.0
    warm(h)
    h.values["VehicleData"]["temp_ambient_K"] = 400.0  # out of range: not used
    h.run(4.0)
    assert h.last.faults & F.AMBIENT_TEMP_IMPLAUSIBLE
    assert h.last.inputs["temp_ambient_K"] == pytest.approx(280.0)
    assert h.last.mode is ServiceMode.DEGRADED
    h.run(1.5)
    assert h.last.inputs["temp_ambient_K"] == pytest.approx(313.15)


def test_coolant_jump_flags_the_sensor_and_substitutes_the_model(harness: Harness) -> None:
    harness.model_K = 358.0
    warm(harness)
    harness.values["CoolantData"]["temp_coolant_engine_out_K"] = 367.15  # +9 K in one frame
    harness.run(0.2)
    v = harness.last
    assert v.faults & F.COOLANT_SENSOR_FAULT
    assert v.measurement_K is None  # the observer runs open loop
    assert v.qualifiers.coolant_engine_out_model is Qualifier.SUBSTITUTE
    assert v.qualifiers.valve_bridge is Qualifier.DEGRADED
    assert v.mode is ServiceMode.DEGRADED
    harness.run(9.0)
    assert harness.last.faults & F.COOLANT_SENSOR_FAULT  # held 10 s after the last jump
    # The jump stays in the 1 s comparison window for a second: clear after 10-11 s.
    harness.run(2.0)
    assert not harness.last.faults & F.COOLANT_SENSOR_FAULT
    # A coolant does not jump: the new level, 9 K from the model, is not the new reference.
    # The sensor stays the suspect (arbitration), the model's engine-out its substitute.
    during = harness.run(30.0)
    assert all(v.faults & F.COOLANT_SENSOR_IRRATIONAL for v in during)
    assert all(v.measurement_K is None and v.reinit_K is None for v in during)
    assert {v.qualifiers.coolant_engine_out_model for v in during} == {Qualifier.SUBSTITUTE}
    # Back to what the model says: believed again after rejoin_s (10 s) of agreement.
    harness.values["CoolantData"]["temp_coolant_engine_out_K"] = 358.15  # a jump again
    harness.run(12.0)  # its rate hold (10-11 s), then 10 s of agreement
    assert harness.last.faults & F.COOLANT_SENSOR_IRRATIONAL
    assert not harness.last.faults & F.COOLANT_SENSOR_FAULT
    harness.run(10.0)
    assert not harness.last.faults & F.COOLANT_SENSOR_IRRATIONAL
    harness.run(2.1)
    assert harness.last.mode is ServiceMode.NORMAL


def test_a_slowly_moving_coolant_is_not_a_jump(harness: Harness) -> None:
    warm(harness)
    for _ in range(60):  # 1 K steps every second: OBD-II resolution on a warm-up
        harness.values["CoolantData"]["temp_coolant_engine_out_K"] += 1.0
        harness.run(1.0)
        assert not harness.last.faults, harness.last.faults


def test_engine_speed_without_engine_running_is_implausible(harness: Harness) -> None:
    warm(harness)
    harness.values["EngineData"]["engine_running"] = False
    harness.run(0.8)
    assert not harness.last.faults & F.INPUT_COMBINATION_IMPLAUSIBLE  # debounced 1 s
    harness.run(0.4)
    assert harness.last.faults & F.INPUT_COMBINATION_IMPLAUSIBLE
    assert harness.last.mode is ServiceMode.FALLBACK
    assert harness.last.inputs["bmep_Pa"] == FALLBACK_BMEP
    harness.values["EngineData"]["engine_running"] = True
    harness.run(1.2)
    assert not harness.last.faults & F.INPUT_COMBINATION_IMPLAUSIBLE


def test_an_engine_coasting_to_rest_after_a_stop_is_plausible(harness: Harness) -> None:
    # A hybrid stops its engine at ~1400 rpm: EngineRunning drops at once while the crankshaft
    # runs down (here 12 000 rpm/s, 20 ms frames) with no load; the mode must not degrade.
    rpm = math.pi / 30.0
    harness.values["EngineData"].update(engine_speed_rad_s=1400 * rpm, bmep_Pa=4.0e5)
    warm(harness)
    harness.values["EngineData"].update(engine_running=False, bmep_Pa=0.0)
    speed = 1400 * rpm
    after = []
    while speed > 0.0:
        speed = max(0.0, speed - 240 * rpm)
        harness.values["EngineData"]["engine_speed_rad_s"] = speed
        after += harness.run(0.02)
    after += harness.run(3.0)
    assert all(v.mode is ServiceMode.NORMAL for v in after)
    assert not any(v.faults for v in after)


def test_a_speed_that_stays_up_after_the_stop_is_still_implausible(harness: Harness) -> None:
    rpm = math.pi / 30.0
    harness.values["EngineData"].update(engine_speed_rad_s=1400 * rpm, bmep_Pa=0.0)
    warm(harness)
    harness.values["EngineData"]["engine_running"] = False
    for k in range(150):  # falls, but far too slowly to be a run-down: 2 rpm per frame
        harness.values["EngineData"]["engine_speed_rad_s"] = (1400 - 2 * k) * rpm
        harness.run(0.02)
    assert harness.last.faults & F.INPUT_COMBINATION_IMPLAUSIBLE


def test_a_stopped_engine_is_plausible(harness: Harness) -> None:
    warm(harness)
    harness.values["EngineData"].update(engine_speed_rad_s=0.0, bmep_Pa=0.0, engine_running=False)
    harness.run(5.0)
    assert harness.last.faults == F(0)


def test_frozen_coolant_sensor_while_the_model_moves(harness: Harness) -> None:
    start = 330.0
    harness.model_K = lambda v: start + (v.t_ns / S) * 0.2  # the model warms 0.2 K/s
    harness.run(100.0)
    assert not harness.last.faults & F.COOLANT_SENSOR_FAULT  # 20 K in 100 s, window 120 s
    harness.run(30.0)
    assert harness.last.faults & F.COOLANT_SENSOR_FAULT
    assert harness.last.qualifiers.coolant_engine_out_model is Qualifier.SUBSTITUTE
    harness.flowing = False  # no flow past the sensor: no verdict either way
    harness.run(1.0)
    assert not harness.last.faults & F.COOLANT_SENSOR_FAULT


def test_model_divergence_reinitialises_from_the_sensor(harness: Harness) -> None:
    harness.model_K = 358.0
    warm(harness)
    harness.model_K = 375.0  # 17 K apart, model above 45 degC, coolant flowing
    verdicts = harness.run(6.0)
    reinit = [v for v in verdicts if v.reinit_K is not None]
    assert len(reinit) == 1
    assert reinit[0].reinit_K == pytest.approx(358.15)
    assert 4.9 * S <= reinit[0].t_ns - verdicts[0].t_ns <= 5.2 * S  # debounce 5 s
    assert harness.last.faults & F.MODEL_DIVERGENCE
    assert harness.last.mode is ServiceMode.DEGRADED
    harness.model_K = 358.0  # the re-initialised model agrees
    harness.run(29.2)  # the fault holds 30 s after the re-initialisation
    assert not harness.last.faults & F.MODEL_DIVERGENCE
    harness.run(3.0)
    assert harness.last.mode is ServiceMode.NORMAL


def test_no_divergence_verdict_below_45_degc(harness: Harness) -> None:
    harness.values["CoolantData"]["temp_coolant_engine_out_K"] = 300.0
    harness.model_K = 315.0
    harness.run(20.0)
    assert not harness.last.faults & F.MODEL_DIVERGENCE


@pytest.mark.parametrize(
    "check",
    [
        ModelCheck(math.nan, True, False, math.nan, math.nan),
        ModelCheck(360.0, True, True, 290.0, 5000.0),
        ModelCheck(360.0, True, True, 290.0, 400.0, energy_residual_J=1e4, energy_scale_J=1e5),
    ],
)
def test_invalid_model_state_reinitialises_and_falls_back(
    harness: Harness, check: ModelCheck
) -> None:
    warm(harness)
    harness.t_ns += 100 * MS
    harness.sup.on_tick(harness.t_ns)
    v = harness.sup.on_model(harness.t_ns, check)
    assert v.reinit_K == pytest.approx(358.15)
    assert v.faults & F.MODEL_STATE_INVALID
    assert v.mode is ServiceMode.FALLBACK
    assert v.qualifiers.valve_bridge is Qualifier.SUBSTITUTE
    harness.run(10.5)
    assert not harness.last.faults & F.MODEL_STATE_INVALID


def test_loop_overrun_degrades_for_its_hold_time(harness: Harness) -> None:
    warm(harness)
    harness.t_ns += 100 * MS
    v = harness.sup.on_tick(harness.t_ns, deadline_missed=True)
    assert v.faults & F.LOOP_OVERRUN
    assert v.mode is ServiceMode.DEGRADED
    harness.run(4.8)
    assert harness.last.faults & F.LOOP_OVERRUN
    harness.run(2.5)
    assert harness.last.mode is ServiceMode.NORMAL


def test_untrusted_restored_state_degrades_for_its_hold_time(harness: Harness) -> None:
    harness.sup.report_restored(0, trusted=False)
    harness.run(5.0)
    assert harness.last.faults & F.RESTORED_STATE_UNTRUSTED
    assert harness.last.mode is ServiceMode.DEGRADED
    harness.run(57.0)
    assert harness.last.mode is ServiceMode.NORMAL


def test_trusted_restored_state_is_normal(harness: Harness) -> None:
    harness.sup.report_restored(0, trusted=True)
    harness.run(2.0)
    assert harness.last.mode is ServiceMode.NORMAL


def test_short_fault_bursts_do_not_toggle_the_mode(harness: Harness) -> None:
    warm(harness)
    modes = []
    for _ in range(10):  # faulty for 0.5 s, good for 1.5 s: shorter than recovery_s
        harness.mute.add("VehicleData")
        modes += [v.mode for v in harness.run(1.5)]
        harness.mute.clear()
        modes += [v.mode for v in harness.run(0.5)]
    first = modes.index(ServiceMode.DEGRADED)
    assert all(m is ServiceMode.DEGRADED for m in modes[first:])


def test_summary_counts_and_durations(harness: Harness) -> None:
    warm(harness)
    for _ in range(2):
        harness.mute.add("VehicleData")
        harness.run(2.0)
        harness.mute.clear()
        harness.run(3.0)
    s = harness.sup.summary()
    vd = s["faults"]["VehicleDataTimeout"]  # type: ignore[index]
    assert vd["occurrences"] == 2
    assert vd["active_s"] == pytest.approx(2 * 1.0, abs=0.25)  # 2 s muted - 1 s timeout each
    assert s["mode_s"]["normal"] > 0  # type: ignore[index]
    assert "VehicleDataTimeout 2x" in harness.sup.statistics.log_line()
