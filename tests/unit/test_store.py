"""The SQLite store: WAL mode, durable alarm log, snapshots and configs across reopen."""

from __future__ import annotations

import sqlite3

import numpy as np
from fmguard.engine import DetectorConfig, StreamDetector
from fmguard.forecasters import make_forecaster
from fmguard.store import AlarmRecord, Store


def test_wal_mode_and_reopen(tmp_path):
    path = tmp_path / "s.db"
    with Store(path) as st:
        st.put_stream("a", {"channels": 3, "L": 50})
        st.put_stream("a", {"channels": 3, "L": 60})  # upsert
        st.add_alarms(
            [
                AlarmRecord(
                    stream="a",
                    k=k,
                    step=k + 1,
                    t=None,
                    g_s=20.0 + k,
                    tau_s=12.8,
                    y_tilde=[1.0],
                    y_hat=[0.0],
                    at=0.0,
                )  # fmt: skip
                for k in (5, 3)
            ]
        )
    assert sqlite3.connect(path).execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    with Store(path) as st:
        assert st.streams() == {"a": {"channels": 3, "L": 60}}
        rows, total = st.alarms("a")
        assert [r.k for r in rows] == [3, 5] and total == 2
        rows, total = st.alarms("a", since=4)
        assert [r.k for r in rows] == [5] and total == 1 and rows[0].g_s == 25.0
        assert st.alarms("b") == ([], 0)


def test_snapshot_round_trip_keeps_calibration(tmp_path):
    rng = np.random.default_rng(1)
    det = StreamDetector(DetectorConfig(profile="paper", m=2, L=20, T_w=21, T_c=10))
    ar = make_forecaster("ar", order=2)
    for k in range(40):
        det.step(np.array([np.sin(0.2 * k), np.cos(0.2 * k)]) + rng.normal(0, 0.01, 2), ar)
    assert det.tau_s is not None
    with Store(tmp_path / "s.db") as st:
        st.put_snapshots([("a", 39, det.to_state(), {"counters": {"accepted": 40}})])
        st.add_calibration("a", step=31, seq=30, tau_s=det.tau_s, sigma_hat=det.sigma_hat.tolist())
    with Store(tmp_path / "s.db") as st:
        snap = st.snapshots()["a"]
        back = StreamDetector.from_state(snap["state"])
        assert snap["seq"] == 39 and snap["counters"]["counters"]["accepted"] == 40
        assert back.tau_s == det.tau_s and back.phase == det.phase and back.k == det.k
        np.testing.assert_array_equal(back.sigma_hat, det.sigma_hat)
        np.testing.assert_array_equal(back.context(), det.context())
        assert st.calibrations("a")[0]["tau_s"] == det.tau_s
        st.delete_stream("a")
        assert st.snapshots() == {} and st.calibrations("a") == []
