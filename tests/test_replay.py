"""Replay of a recorded flight through today's control law (``swarm replay``).

tests/data/replay_flight/ is a short flight (3 vehicles, ~5 s of mission) flown by
``swarm run`` on the bundled emulator. Replaying it with unchanged code must give exactly
the setpoints the flight sent: bit for bit on the kind of CPU it was recorded on, and to
``FLOAT_NOISE`` on another (numpy's vectorised ``exp`` gives other last bits with AVX-512
than with AVX2: 1e-17 m/s seen on an AMD EPYC for a flight recorded on AVX-512). ANY
deliberate change to the control law (tick, game,
solvers, avoidance, controller, formation, or a default they read) makes
``test_committed_flight_replays_exactly`` fail BY DESIGN: check that the change was meant,
then re-record the flight with

    .venv/bin/python tests/test_replay.py --record

and commit the new tests/data/replay_flight/.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from commander import cli
from commander.record import Recorder, TickRecord
from commander.replay import REPLAY_TOLERANCE, ReplayError, load_record, replay

DATA = Path(__file__).parent / "data"
FLIGHT = DATA / "replay_flight"
MISSION = DATA / "replay_3.yaml"
FLOAT_NOISE = 1e-12
"""[m/s] Largest replay difference taken as the CPU's rounding, not a change of the law (a
changed gain moves the setpoints by more than 1e-3)."""
RECORDED_FILES = ("mission.yaml", "ticks.npz", "telemetry.csv", "events.jsonl", "summary.json")
RERECORD = ("the control law's setpoints changed against the recorded flight in "
            "tests/data/replay_flight/. If the change to the control law is deliberate, "
            "re-record the flight with `.venv/bin/python tests/test_replay.py --record` "
            "and commit tests/data/replay_flight/; if not, this is a regression.")


@pytest.fixture
def flight(tmp_path: Path) -> Path:
    """A copy of the committed flight: replay writes replay.json and figures into it."""
    return Path(shutil.copytree(FLIGHT, tmp_path / "flight"))


def test_committed_flight_replays_exactly():
    record = load_record(FLIGHT)
    assert record.exact and record.source == "ticks.npz"
    assert len(record.t) > 50 and record.n == 3
    report = replay(record)
    per_vehicle = {v["sysid"]: (v["max"], v["first_divergence_t"]) for v in report.vehicles}
    assert report.max <= FLOAT_NOISE, f"{RERECORD}\n{report.table()}\n{per_vehicle}"
    assert report.first_divergence_t is None, RERECORD
    assert all(v["ticks"] == len(record.t) for v in report.vehicles)


def test_replay_detects_a_changed_gain():
    record = load_record(FLIGHT)
    report = replay(record, overrides={"eta2": 2.0 * record.mission.game.eta2})
    assert report.diverged and report.max > 1e-3
    assert report.first_divergence_t is not None
    assert record.t[0] <= report.first_divergence_t <= record.t[-1]
    assert report.first_divergence_sysids
    assert all(v["first_divergence_t"] is not None for v in report.vehicles
               if v["sysid"] in report.first_divergence_sysids)
    assert report.overrides == {"eta2": 2.0 * record.mission.game.eta2}
    # The record is not consumed: the unchanged law still replays to zero afterwards.
    assert replay(record).max <= FLOAT_NOISE


def test_replay_detects_a_different_solver_stream():
    """Same law, solver random stream advanced by one draw: the stochastic solver commands
    differently from the first tick it searches on (a tick where no vehicle is coupled
    draws nothing), which is why the stream is part of the record."""
    record = load_record(FLIGHT)
    record.rng.random()
    report = replay(record)
    assert report.diverged and record.t[0] <= report.first_divergence_t < record.t[-1]
    # The stream as recorded: no divergence.
    assert replay(load_record(FLIGHT)).max <= FLOAT_NOISE


def test_csv_source_is_approximate():
    record = load_record(FLIGHT, "csv")
    assert not record.exact and record.source == "telemetry.csv"
    report = replay(record)
    # Positions rounded to 0.1 mm are not what the tick saw; the difference is small.
    assert 0.0 < report.max < 0.5
    assert "approximate inputs" in report.table()


def test_cli_replay_writes_report_and_figures(flight: Path, capsys):
    assert cli.run(["replay", str(flight), "--figures", "--check"]) == 0
    out = capsys.readouterr().out
    assert "no divergence" in out and "sysid" in out
    rep = json.loads((flight / "replay.json").read_text())
    assert rep["exact"] and rep["max"] <= FLOAT_NOISE and rep["first_divergence_t"] is None
    assert [v["sysid"] for v in rep["vehicles"]] == [1, 2, 3]
    assert rep["tolerance"] == REPLAY_TOLERANCE
    for name in ("trajectories.png", "formation_error.png", "separation.png"):
        assert (flight / name).stat().st_size > 1000


def test_cli_replay_with_a_setting_reports_divergence(flight: Path, capsys):
    out = flight / "what-if.json"
    code = cli.run(["replay", str(flight), "--set", "eta2=3.0", "--out", str(out),
                    "--check", "--json"])
    assert code == 1
    rep = json.loads(capsys.readouterr().out)
    assert rep["max"] > 0 and rep["first_divergence_t"] is not None
    assert rep["overrides"] == {"eta2": 3.0}
    assert json.loads(out.read_text())["max"] == rep["max"]


def test_cli_replay_bad_input(tmp_path: Path, capsys):
    assert cli.run(["replay", str(tmp_path)]) == 2
    assert "mission as flown" in capsys.readouterr().err
    with pytest.raises(ReplayError):
        load_record(FLIGHT, "tlog")
    assert cli.run(["replay", str(FLIGHT), "--set", "nope=1", "--out", str(tmp_path / "r")]) == 2
    assert "nope" in capsys.readouterr().err
    assert cli.run(["replay", str(FLIGHT), "--solver", "nope", "--out", str(tmp_path / "r")]) == 2
    assert "unknown solver 'nope'" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_recorder_writes_exact_tick_inputs(tmp_path: Path):
    """ticks.npz keeps full precision (the CSV rounds), the obstacles of dropped vehicles
    in their order, and the generator state before the first tick."""
    rng = np.random.default_rng(12)
    rec = Recorder(tmp_path / "run", [1, 2, 3], MISSION.read_text())
    rec.begin_control("ivya-nash", rng)
    state = rng.bit_generator.state
    rng.random(5)  # the run goes on drawing; the record keeps the state it started with
    pos = np.array([[0.123456789, 1.0, -1.5], [1.2, 0.0, -1.5], [2.4, 0.0, -1.5]])
    others = (np.array([[5.0, 5.0, -1.0]]), np.array([0.3]))
    vel = np.array([[0.3, 0.0, 0.0], [0.2, 0.1, 0.0], [0.1, 0.0, -0.1]])
    for k in range(3):
        active = np.array([True, True, k == 0])
        rec.tick(TickRecord(t=0.05 * k, phase="mission", active=active, pos=pos + k,
                            vel=vel, cmd=np.full((3, 3), 0.1 * k),
                            slots=pos, true_pos=None, solver_ms=1.0, nash_gap=np.nan,
                            fitness=0.0, interventions=0,
                            others=None if k == 0 else others,
                            age=np.where(active, 0.1234567 + k, 0.0),
                            uplink=np.where(active, 0.0765432, 0.0),
                            accuracy=None if k == 2 else np.where(active, 0.291 + k, np.nan)))
    rec.close()
    record = load_record(tmp_path / "run")
    # The latency inputs the ticks were given, exactly, and as the tick takes them.
    assert record.format == 3 and record.latency_recorded
    assert record.age[0, 0] == 0.1234567 and record.age[1].tolist() == [1.1234567] * 2 + [0.0]
    tick1 = record.latency_inputs(1)
    assert tick1["uplink"].tolist() == [0.0765432, 0.0765432, 0.0]
    assert np.array_equal(tick1["velocities"], np.where(record.active[1][:, None], vel, 0.0))
    # The estimator accuracy each tick was given (NaN where it was given none).
    assert np.array_equal(tick1["accuracy"], [1.291, 1.291, np.nan], equal_nan=True)
    assert np.isnan(record.latency_inputs(2)["accuracy"]).all()
    assert record.pos[0, 0, 0] == 0.123456789 and record.pos[2, 1, 0] == 3.2
    assert list(record.others_count) == [0, 1, 1]
    assert np.array_equal(record.others_centre[1, :1], others[0])
    assert np.isnan(record.others_centre[1, 1:]).all()
    assert record.rng.bit_generator.state == state
    assert record.method == "ivya-nash" and record.sysids == [1, 2, 3]
    assert record.active[:, 2].tolist() == [True, False, False]


def _rewrite_ticks(run_dir: Path, fmt: int, drop: tuple[str, ...] = ()) -> None:
    path = run_dir / "ticks.npz"
    with np.load(path) as z:
        data = {k: z[k] for k in z.files if k not in drop}
    meta = json.loads(str(data["meta"]))
    data["meta"] = np.array(json.dumps({**meta, "format": fmt}))
    np.savez_compressed(path, **data)


def test_a_record_from_before_latency_replays_with_none_and_a_newer_one_is_refused(
        flight: Path):
    """ticks.npz format 1 has no age or uplink, and its flight's tick was given neither nor
    the velocities: replay gives it the same (the control law's defaults), and says so."""
    _rewrite_ticks(flight, 1, drop=("age", "uplink"))
    record = load_record(flight)
    assert record.format == 1 and not record.latency_recorded
    assert record.latency_inputs(0) == {}
    report = replay(record)
    assert not report.latency_recorded and not report.to_dict()["latency_recorded"]
    assert "no data age or uplink in the record" in report.table()
    _rewrite_ticks(flight, 99)
    with pytest.raises(ReplayError, match="format 99 is newer"):
        load_record(flight)


def record_flight(dest: Path = FLIGHT) -> Path:
    """Fly MISSION with `swarm run` on the bundled emulator and keep its record in dest."""
    with tempfile.TemporaryDirectory() as tmp:
        # Any outcome will do (under load the 6 s limit may come first): the record is what
        # the law did with what it measured.
        subprocess.run([sys.executable, "-m", "commander.cli", "run", str(MISSION),
                        "--speed", "2", "--no-plots", "--quiet", "--out", tmp], check=False)
        (run_dir,) = Path(tmp).iterdir()
        if not (run_dir / "ticks.npz").exists():
            raise SystemExit(f"{run_dir}: the flight recorded no mission ticks")
        dest.mkdir(parents=True, exist_ok=True)
        for name in RECORDED_FILES:
            shutil.copy2(run_dir / name, dest / name)
    return dest


if __name__ == "__main__":
    if sys.argv[1:] != ["--record"]:
        raise SystemExit("usage: python tests/test_replay.py --record")
    print(f"recorded {record_flight()}")
