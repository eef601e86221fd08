"""The study's ledger: segments of the real CLIs, their wall time and the CPU time other guests took (steal)."""

from __future__ import annotations

import json
import sys

import pytest


def test_cpu_times_read_the_steal_column_and_refuse_what_lacks_it(tmp_path):
    from lerobot_hiervla.study.ledger import cpu_times, mean_steal, steal_fraction

    stat = tmp_path / "stat"
    #            user nice system idle iowait irq softirq steal guest guest_nice
    stat.write_text("cpu  300 10 90 500 20 5 25 50 40 0\ncpu0 150 5 45 250 10 2 13 25 20 0\n")
    assert cpu_times(stat) == (1000, 50)  # guest time is inside user time already: not counted twice
    stat.write_text("cpu  300 10 90 500\n")  # an old kernel: no steal column
    assert cpu_times(stat) is None
    assert cpu_times(tmp_path / "missing") is None
    assert steal_fraction((1000, 50), (3000, 550)) == 0.25
    assert steal_fraction(None, (3000, 550)) is None and steal_fraction((1000, 50), (1000, 50)) is None
    records = [{"wall_s": 100, "cpu_steal": 0.0}, {"wall_s": 300, "cpu_steal": 0.4}, {"wall_s": 50}]
    assert mean_steal(records) == 0.3  # wall-weighted; a record without a reading does not count
    assert mean_steal([{"wall_s": 50}]) is None


def test_a_segment_records_its_steal_and_a_killed_one_keeps_it_from_its_heartbeat(tmp_path, monkeypatch):
    from lerobot_hiervla.study import ledger as ledger_mod
    from lerobot_hiervla.study.ledger import Ledger, run_logged

    readings = iter(range(10_000))
    # Each reading is 1000 ticks after the last, 100 of them stolen: 10 % over any stretch.
    monkeypatch.setattr(ledger_mod, "cpu_times", lambda: (lambda n: (1000 * (n + 1), 50 + 100 * n))(next(readings)))
    monkeypatch.setattr(ledger_mod, "HEARTBEAT_S", 0.05)
    ledger, heartbeat = Ledger(tmp_path / "ledger.jsonl"), tmp_path / "run" / "segment.json"
    rec = run_logged([sys.executable, "-c", "import time; time.sleep(0.4)"], tmp_path / "run.log", {}, ledger,
                     {"run": "r", "kind": "train"}, heartbeat)
    assert rec["returncode"] == 0 and rec["cpu_steal"] == pytest.approx(0.1)
    assert ledger.records("r")[0]["cpu_steal"] == pytest.approx(0.1)
    # A study killed mid-segment leaves its last heartbeat: the next start closes it with the steal so far.
    heartbeat.write_text(json.dumps({"record": {"run": "r", "kind": "train"}, "start": 100.0, "last": 160.0,
                                     "step": 7, "cpu_start": [1000, 0], "cpu_last": [3000, 600]}))
    closed = ledger.close_open_segment(heartbeat)
    assert closed["interrupted"] and closed["wall_s"] == 60.0 and closed["cpu_steal"] == 0.3
    assert not heartbeat.exists() and ledger.records("r")[-1]["cpu_steal"] == 0.3
    # A heartbeat from before steal was measured closes as it did, without a reading.
    heartbeat.write_text(json.dumps({"record": {"run": "r", "kind": "train"}, "start": 0.0, "last": 5.0}))
    assert ledger.close_open_segment(heartbeat)["cpu_steal"] is None


def test_a_runs_budget_is_charged_for_calibration_and_training_only(tmp_path):
    from lerobot_hiervla.study.ledger import Ledger

    ledger = Ledger(tmp_path / "ledger.jsonl")
    for kind, wall in [("calibrate", 30.0), ("train", 100.0), ("eval", 500.0), ("probe", 70.0), ("train", 20.5)]:
        ledger.add(run="r", kind=kind, wall_s=wall)
    ledger.add(run="other", kind="train", wall_s=1000.0)
    assert [r["kind"] for r in ledger.budget_segments("r")] == ["calibrate", "train", "train"]  # in the order run
    assert ledger.wall_s("r") == 150.5  # evaluation and probes of the run are not training time
    assert ledger.budget_segments("missing") == [] and ledger.wall_s("missing") == 0
