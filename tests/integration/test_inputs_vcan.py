"""Inputs from a vehicle's own bus on real SocketCAN (vcan0), can-utils as the independent
client: the daemon polling a simulated OBD-II ECU over ISO-TP (can-isotp in user space),
compared with `vtms-ecu import` of the same recording and with a replay of candump's log; a
J1939 engine with "not available" values; a user DBC with an authenticated (SecOC) message,
a replayed frame and a wrong MAC sent with cansend. Runs inside ../shared/vcan/run-in-vcan.sh.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from test_service_vcan import Proc

from vtms_ecu.canio.dbc import SIGMA_SIGNALS, load_database, not_available_value

pytestmark = [
    pytest.mark.vcan,
    pytest.mark.skipif(os.environ.get("VCAN_GUEST") != "1", reason="needs run-in-vcan.sh"),
    pytest.mark.skipif(shutil.which("candump") is None, reason="can-utils not installed"),
]

REPO = Path(__file__).resolve().parents[2]
CHANNEL = "vcan0"
RECORDING = "carobd/live1.csv"
#: Seconds of the drive polled live (the guest's one CPU runs ECU, daemon and candump).
LIVE_S = 60.0


def _env() -> dict[str, str]:
    env = dict(os.environ)
    paths = [str(REPO / "src"), str(REPO / "tests" / "inputs"), env.get("PYTHONPATH", "")]
    env["PYTHONPATH"] = os.pathsep.join(paths)
    env.pop("NOTIFY_SOCKET", None)
    return env


class Candump:
    """``candump -l`` (a log file) in the background."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.popen = subprocess.Popen(
            ["candump", "-l", CHANNEL], cwd=folder,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip

    def stop(self) -> Path:
        self.popen.terminate()
        self.popen.wait(timeout=10)
        (log,) = self.folder.glob("candump-*.log")
        return log


def _python(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, *args], env=_env(), stderr=subprocess.PIPE, text=True)


def _end(proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
    """Wait for a helper process (terminate it if it is still running) and close its pipe."""
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.terminate()
        proc.wait(timeout=10)
    if proc.stderr is not None:
        proc.stderr.close()


def _wait_line(proc: subprocess.Popen, marker: str) -> str:
    for line in proc.stderr:  # type: ignore[union-attr]
        if marker in line:
            return line
    raise AssertionError(f"no {marker!r}")


LOOP_OVERRUN = 1 << 13
TIMEOUTS = (1 << 0) | (1 << 2) | (1 << 4)


def _until(live: pd.DataFrame, bits: int) -> pd.DataFrame:
    """The rows before the first one with any of ``bits`` in FaultFlags."""
    bad = (live["FaultFlags"].astype(int) & bits) != 0
    return live.iloc[: int(np.argmax(bad.to_numpy()))] if bad.any() else live


def _outputs(log: Path) -> pd.DataFrame:
    """The daemon's published VirtualTemps/VirtualTempStatus in candump's log, by time, with
    the latest VirtualTempSigma before them (NaN: none yet; NotAvailable as NaN too)."""
    db = load_database()
    temps = db.get_message_by_name("VirtualTemps")
    status = db.get_message_by_name("VirtualTempStatus")
    sigma = db.get_message_by_name("VirtualTempSigma")
    rows = []
    last: dict[str, float] = {}
    sigmas: dict[str, float] = {name: np.nan for name in SIGMA_SIGNALS.values()}
    for line in log.read_text().splitlines():
        stamp, _iface, frame = line.split()
        can_id, data = frame.split("#")
        if int(can_id, 16) == temps.frame_id:
            last = dict(temps.decode(bytes.fromhex(data)), t=float(stamp.strip("()")))
        elif int(can_id, 16) == status.frame_id and last:
            decoded = status.decode(bytes.fromhex(data), decode_choices=False)
            rows.append({**last, **decoded, **sigmas})
        elif int(can_id, 16) == sigma.frame_id:
            decoded = sigma.decode(bytes.fromhex(data), decode_choices=False)
            for name in SIGMA_SIGNALS.values():
                na = not_available_value(sigma.get_signal_by_name(name))
                value = float(decoded[name])
                sigmas[name] = np.nan if na is not None and np.isclose(value, na) else value
    return pd.DataFrame(rows)


@pytest.fixture(scope="module")
def obd_session(tmp_path_factory, shared_data):
    """The daemon polls the simulated ECU (slow and dropped answers, no ambient PID)."""
    from vtms_ecu.recordings import read_recording
    from vtms_ecu.vehicle import load_vehicle

    folder = tmp_path_factory.mktemp("obd")
    recording = shared_data / RECORDING
    vehicle_path = REPO / "src/vtms_ecu/vehicles/toyota_etios_1.5.toml"
    table = read_recording(recording, "carobd", load_vehicle(vehicle_path))
    ambient = float(table["ambient_temp_degC"].iloc[0])  # the import's estimate
    text = (REPO / "src/vtms_ecu/maps/obd2.toml").read_text()
    text = text.replace(
        "[inputs.ambient]\npid = 0x46", f"[inputs.ambient]\nconstant_degC = {ambient}"
    )
    # The guest's one CPU runs ECU, daemon and candump: a PID may wait a second for its turn.
    text = text.replace("# max_age_ms = 1000", "max_age_ms = 3000")
    assert "max_age_ms = 3000" in text
    obd_map = folder / "obd.toml"
    obd_map.write_text(text)
    dump = Candump(folder)
    time.sleep(0.5)
    ecu = _python("-m", "vtms_ecu.service.obd_sim", "--channel", CHANNEL, "--recording",
                  str(recording), "--slow-ms", "30", "--drop-every", "10",
                  "--duration", str(LIVE_S + 30))  # fmt: skip
    daemon = None
    try:
        t0_unix = float(_wait_line(ecu, "obd_ecu_started").split("t0_unix=")[1])
        daemon = Proc("run", "--interface", "socketcan", "--channel", CHANNEL,
                      "--inputs", str(obd_map), "--vehicle", str(vehicle_path),
                      "--duration", str(LIVE_S))  # fmt: skip
        code = daemon.popen.wait(timeout=LIVE_S + 60)
        daemon.wait_for(" stopped ")
    finally:
        if daemon is not None:
            daemon.kill()
        ecu.terminate()
        _end(ecu)
        log = dump.stop()
    return {"log": log, "map": obd_map, "vehicle": vehicle_path, "recording": recording,
            "t0_unix": t0_unix, "code": code, "daemon_log": "".join(daemon.log),
            "ambient": ambient}  # fmt: skip


def test_the_daemon_polls_over_isotp_and_counts_the_bad_answers(obd_session):
    assert obd_session["code"] == 0, obd_session["daemon_log"]
    stopped = next(x for x in obd_session["daemon_log"].splitlines() if " stopped " in x)
    counts = dict(kv.split("=") for kv in stopped.split() if "=" in kv)
    assert int(counts["obd.missing"]) >= 5  # every tenth request dropped
    # Supported: 0x04 0x05 0x0C 0x0D, one request of four at 5 Hz, less the dropped ones.
    for pid in ("04", "05", "0C", "0D"):
        # 5 Hz less every tenth request; in the guest (one CPU for the ECU, the daemon and
        # candump) 2.75/s was seen on a loaded host. The host figure: docs/inputs.md.
        rate = int(counts[f"obd.pid.{pid}"]) / LIVE_S
        print(f"obd poll on vcan0: PID 0x{pid} {rate:.2f} /s")  # docs/inputs.md quotes it
        assert rate >= 2.0, (pid, rate)
    assert "obd.pid.46" not in counts  # the car has no ambient PID: never asked


def test_the_live_poll_matches_the_import_of_the_same_recording(obd_session, tmp_path):
    """`vtms-ecu import` of the recording, replayed, against what the daemon published.

    Both start their model at the same point of the drive: the import from the recording cut
    where the daemon's model started (after its start-up in the guest), with the same ambient.
    """
    live = _outputs(obd_session["log"])
    live = live[live["ServiceMode"] != 0]  # INIT: no model yet
    # A timeout in the guest (one CPU for everything, on a shared host) would put the daemon
    # on substitutes a replay of the recording never sees: compare before any.
    live = _until(live, TIMEOUTS)
    assert len(live) >= 100, "inputs timed out within 10 s in the guest: nothing to compare"
    t_rec = live["t"].to_numpy() - obd_session["t0_unix"]  # recording time of each frame
    raw = pd.read_csv(obd_session["recording"], skipinitialspace=True, index_col=False)
    raw = raw.loc[:, [c for c in raw.columns if not c.startswith("Unnamed")]]
    run_time = pd.to_numeric(raw[raw.columns[0]], errors="coerce")
    cut = raw[run_time >= t_rec[0]]
    t_cut = float(pd.to_numeric(cut[cut.columns[0]]).iloc[0])
    table = tmp_path / "cut.csv"
    cut.to_csv(table, index=False)
    imported = tmp_path / "imported.log"
    env = _env()
    run = [sys.executable, "-m", "vtms_ecu.cli.main"]
    subprocess.run([*run, "import", str(table), "--preset", "carobd",
                    "--vehicle", str(obd_session["vehicle"]), "--out", str(imported),
                    "--ambient-degc", str(obd_session["ambient"])],
                   check=True, env=env, capture_output=True, timeout=300)  # fmt: skip
    out = tmp_path / "imported.csv"
    subprocess.run([*run, "replay", str(imported), "--vehicle", str(obd_session["vehicle"]),
                    "--out", str(out)], check=True, env=env, capture_output=True,
                   timeout=300)  # fmt: skip
    reference = pd.read_csv(out)
    reference = reference[reference["ServiceMode"] != 0]  # INIT: no model yet
    both = t_rec >= reference["time_s"].iloc[0] + t_cut
    assert both.sum() >= 100
    errors = {}
    abs_errors = {}
    for name in ("CoolantTempEngineOutModel", "ValveBridgeTemp"):
        ref = np.interp(t_rec[both], reference["time_s"] + t_cut, reference[name])
        err = np.abs(live[name].to_numpy()[both] - ref)
        abs_errors[name] = err
        errors[name] = (float(np.median(err)), float(np.max(err)))
    # The same drive, sampled differently: the daemon polls each PID at 5 Hz (every tenth
    # answer dropped, 30 ms late) and holds it, import interpolates between the ~1 s rows of
    # a 1 degC-resolution coolant reading that corrects the model; the daemon's model started
    # up to 0.1 s from the cut. So the slow coolant path agrees within a degree (median) and
    # two; the valve bridge follows load within seconds and differs more when a load step is
    # seen half a second apart (measured on vcan: coolant 0.3 and 1.1 K, valve bridge 0.8 and
    # 3.6 K; coolant 0.6 K median in another run).
    assert errors["CoolantTempEngineOutModel"][0] <= 1.0, errors
    assert errors["CoolantTempEngineOutModel"][1] <= 2.0, errors
    # Started mid-drive without a stored state, the model does not know how far the metal
    # leads the coolant: the valve bridge starts with a sigma of tens of K and Degraded, and
    # the observer resolves the lead from the coolant, which the two runs sample differently.
    # So where the daemon publishes it Valid the limits are 3 K (median) and 6 K (as measured
    # before the sigma: 0.8 and 3.6 K); everywhere it agrees within 2 sigma of what the daemon
    # publishes with it (the import's run carries the same uncertainty).
    err = abs_errors["ValveBridgeTemp"]
    vb_sigma = live["ValveBridgeTempSigma"].to_numpy()[both]
    assert np.isfinite(vb_sigma).all(), "no sigma published with a running model"
    assert (err <= 2.0 * vb_sigma).all(), (errors, float(np.max(err / vb_sigma)))
    valid = live["ValveBridgeTempQual"].to_numpy()[both] == 0
    if valid.sum() >= 10:  # enough Valid ticks for a median
        assert float(np.median(err[valid])) <= 3.0, errors
        assert float(np.max(err[valid])) <= 6.0, errors
    print(
        "import vs live poll, median and max |error| [K]:", errors,
        "valve bridge sigma median [K]:", float(np.median(vb_sigma)),
        "Valid ticks:", int(valid.sum()),
    )  # fmt: skip


def test_candumps_log_of_the_poll_replays_to_the_live_results(obd_session, tmp_path):
    out = tmp_path / "replayed.csv"
    subprocess.run([sys.executable, "-m", "vtms_ecu.cli.main", "replay", str(obd_session["log"]),
                    "--inputs", str(obd_session["map"]), "--vehicle", str(obd_session["vehicle"]),
                    "--out", str(out)], check=True, env=_env(), capture_output=True,
                   timeout=300)  # fmt: skip
    replayed = pd.read_csv(out)
    live = _outputs(obd_session["log"])
    assert len(replayed) >= LIVE_S * 10 * 0.8
    # Each live frame on the replay's tick grid: its tick was scheduled LoopLag before it went
    # out (candump's time, a little after the daemon sent it).
    sched = live["t"].to_numpy() - live["LoopLag"].to_numpy() / 1e3
    k = np.round((sched - sched[0]) / 0.1).astype(int)
    ok = k < len(replayed)
    for name, tolerance_K in (("ValveBridgeTemp", 2.0), ("CoolantTempEngineOutModel", 0.5)):
        diff = np.abs(live[name].to_numpy()[ok] - replayed[name].to_numpy()[k[ok]])
        # Where the guest's loop ran late it skipped ticks (one longer model step) where the
        # replay took two, and it stamped frames when it got to them, after candump did: a
        # 5 Hz answer then counts for the next tick. The valve bridge, which follows load
        # within seconds, differs by up to 1.5 K (measured), the slow coolant path by 0.1 K.
        assert np.max(diff) <= tolerance_K, (name, float(np.max(diff)))
        assert np.median(diff) <= 0.5, (name, float(np.median(diff)))


J1939_SENDER = """
import os, sys, time, can
from vtms_ecu.service.j1939_sim import J1939Engine
engine = J1939Engine(rpm=1400.0, torque_pct=40.0, coolant_degC=85.0)
bus = can.Bus(interface="socketcan", channel="vcan0")
print("j1939_started", file=sys.stderr, flush=True)
next_t = time.monotonic()
while not os.path.exists(sys.argv[2]):
    if os.path.exists(sys.argv[1]):
        engine.coolant_raw = 0xFF  # the coolant sensor: not available
    for frame in engine.step(10_000_000):
        bus.send(frame)
    next_t += 0.01
    time.sleep(max(next_t - time.monotonic(), 0.0))
"""


def test_a_j1939_engine_with_not_available_values(tmp_path):
    dump = Candump(tmp_path)
    fail, done = tmp_path / "fail", tmp_path / "done"
    sender = _python("-c", J1939_SENDER, str(fail), str(done))
    daemon = None
    try:
        _wait_line(sender, "j1939_started")
        daemon = Proc("run", "--interface", "socketcan", "--channel", CHANNEL,
                      "--inputs", "j1939")  # fmt: skip
        daemon.wait_for(" ready ")
        time.sleep(8.0)
        fail.touch()  # from now on the coolant sensor is "not available"
        time.sleep(4.0)
        assert daemon.stop() == 0
    finally:
        done.touch()
        if daemon is not None:
            daemon.kill()
        _end(sender)
        log = dump.stop()
    out = _outputs(log)
    assert len(out) > 100
    flags = out["FaultFlags"].astype(int).to_numpy()
    # Before the sensor fails: no coolant fault; after: CoolantSensorFault (bit 10) and the
    # engine-out coolant published as the model's substitute (qualifier 2).
    assert any(f & (1 << 10) == 0 for f in flags[: len(flags) // 2])
    assert flags[-1] & (1 << 10)
    assert out["CoolantTempEngineOutModelQual"].iloc[-1] == 2
    stopped = next(x for x in daemon.log if " stopped " in x)
    assert "rx.ET1.not_available=" in stopped, stopped


SECOC_SENDER = """
import os, sys, time, can
from user_bus import UserCar
car = UserCar()
bus = can.Bus(interface="socketcan", channel="vcan0")
print("car_started", file=sys.stderr, flush=True)
k = 0
next_t = time.monotonic()
while not os.path.exists(sys.argv[1]):
    for frame in car.frames(k * 10_000_000):
        bus.send(frame)
    k += 1
    next_t += 0.01
    time.sleep(max(next_t - time.monotonic(), 0.0))
"""


def test_secoc_input_rejects_a_replayed_frame_and_a_wrong_mac(tmp_path):
    sys.path.insert(0, str(REPO / "tests" / "inputs"))
    from user_bus import secoc_map

    secoc = secoc_map(tmp_path)
    dump = Candump(tmp_path)
    done = tmp_path / "done"
    sender = _python("-c", SECOC_SENDER, str(done))
    daemon = None
    try:
        _wait_line(sender, "car_started")
        daemon = Proc("run", "--interface", "socketcan", "--channel", CHANNEL,
                      "--inputs", str(secoc))  # fmt: skip
        daemon.wait_for(" ready ")
        time.sleep(3.0)
        first = subprocess.run(["candump", "-L", "-n", "1", f"{CHANNEL},3A0:7FF"],
                               capture_output=True, text=True, timeout=30,
                               check=True).stdout.split()[2]  # fmt: skip
        time.sleep(1.0)
        subprocess.run(["cansend", CHANNEL, first], check=True)  # a recorded frame, again
        can_id, data = first.split("#")
        forged = data[:-2] + f"{int(data[-2:], 16) ^ 0xFF:02X}"
        subprocess.run(["cansend", CHANNEL, f"{can_id}#{forged}"], check=True)  # wrong MAC
        time.sleep(1.0)
        assert daemon.stop() == 0
    finally:
        done.touch()
        if daemon is not None:
            daemon.kill()
        _end(sender)
        dump.stop()
    stopped = next(x for x in daemon.log if " stopped " in x)
    assert "rx.SECURE_COOLANT.replayed=1" in stopped, stopped
    assert "rx.SECURE_COOLANT.not_authentic=1" in stopped, stopped
