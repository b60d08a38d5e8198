"""``fmguard bench forecast`` end to end on the small TimesFM 2.5 configuration (seconds).

The full-size run (random weights, 34 series) is the benchmark itself, not a test; here the
same code runs with ``--small`` through the real CLI dispatch and the JSON it writes is checked.
"""

from __future__ import annotations

import json

import numpy as np
from fmguard.cli import main
from fmguard.forecasters.timesfm_backend import SMALL_SIZE, save_random_checkpoint

KEYS = {
    "weights",
    "device",
    "torch_version",
    "timesfm_version",
    "parameters",
    "n_series",
    "context",
    "authors_pattern",
    "fmguard_pattern",
    "fmguard_pattern_flip_on",
    "speedup_vs_authors_pattern",
    "ar",
    "ar_channel_steps_per_s",
    "agreement",
}


def test_bench_forecast_small_writes_labelled_positive_numbers(tmp_path):
    path = tmp_path / "out" / "forecast.json"
    argv = ["bench", "forecast", "--small", "--series", "4", "--context", "40", "--repeats", "2"]
    assert main([*argv, "--json", str(path)]) == 0
    r = json.loads(path.read_text())
    assert KEYS <= set(r)
    assert r["weights"] == "random" and r["small_config"] is True
    assert r["parameters"] == 3_212_864 and r["n_series"] == 4 and r["context"] == 40
    for key in ("authors_pattern", "fmguard_pattern", "fmguard_pattern_flip_on"):
        assert r[key]["s_per_step_median"] > 0 and len(r[key]["s_per_step_samples"]) == 2
    assert r["speedup_vs_authors_pattern"] > 0 and r["ar_channel_steps_per_s"] > 0
    # every number is labelled with the forecaster and the configuration that produced it
    a, f, ff = r["authors_pattern"], r["fmguard_pattern"], r["fmguard_pattern_flip_on"]
    assert a["config"]["max_context"] == 512 and a["config"]["per_core_batch_size"] == 1
    assert a["config"]["force_flip_invariance"] is True and a["extrapolated"] is False
    assert f["forecaster"] == "timesfm" and f["config"]["compiled_max_context"] == 64
    assert f["config"]["flip_invariance"] is False and ff["config"]["flip_invariance"] is True
    assert f["config"]["weights"] == "random" and r["ar"]["forecaster"] == "ar"
    # with flip on in both, fmguard's pattern computes the authors' forecast (float32 round-off)
    ag = r["agreement"]
    assert ag["fmguard_flip_on_vs_authors_max_abs_diff"] < 1e-4 * ag["context_std"]
    assert np.isclose(
        r["speedup_vs_authors_pattern"],
        a["s_per_step_median"] / f["s_per_step_median"],
    )


def test_bench_forecast_checkpoint_and_extrapolation(tmp_path):
    ckpt = save_random_checkpoint(tmp_path / "small", SMALL_SIZE, seed=1).parent
    argv = ["bench", "forecast", "--checkpoint", str(ckpt), "--series", "6", "--context", "30"]
    path = tmp_path / "r.json"
    assert main([*argv, "--repeats", "1", "--authors-series", "2", "--json", str(path)]) == 0
    r = json.loads(path.read_text())
    # the file's metadata says its weights are random, so the result says so too
    assert r["weights"] == "random" and r["fmguard_pattern"]["config"]["weights"] == "random"
    a = r["authors_pattern"]
    assert a["series_timed"] == 2 and a["extrapolated"] is True
    assert a["s_per_step_samples"][0] > 0 and r["parameters"] == 3_212_864


def test_bench_forecast_bad_options_exit_2(capsys):
    assert main(["bench", "forecast", "--small", "--series", "0"]) == 2
    assert "--series" in capsys.readouterr().err
    assert main(["bench", "forecast", "--small", "--series", "3", "--authors-series", "5"]) == 2
    assert "--authors-series" in capsys.readouterr().err
