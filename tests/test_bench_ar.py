"""``fmguard bench ar``: full refit, sliding-window update (numpy and numba) side by side."""

import json

from fmguard.bench.ar import bench
from fmguard.cli import main


def test_bench_ar_small(tmp_path):
    r = bench(contexts=68, lengths=(20, 30), steps=3, warmup=2, signals="ieee14", log=lambda s: 0)
    assert [row["L"] for row in r["results"]] == [20, 30]
    for row in r["results"]:
        assert row["full_refit"]["ms_per_step_median"] > 0
        assert row["incremental"]["ms_per_step_median"] > 0
        assert row["max_diff_over_bound"] <= 1.0
        assert row["max_diff_over_bound_numpy"] <= 1.0
        if "incremental_numba" in r["variants"]:
            assert row["incremental_numba"]["ms_per_step_median"] > 0
            assert row["max_diff_over_bound_numba"] <= 1.0
            assert row["speedup_numba_over_numpy_incremental"] > 0
    assert r["compile"] is None  # timed only when asked (two fresh processes)
    out = tmp_path / "ar.json"
    args = ["bench", "ar", "--contexts", "20", "--lengths", "20", "--steps", "2", "--no-compile"]
    assert main([*args, "--warmup", "2", "--signals", "synthetic", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["results"][0]["L"] == 20
