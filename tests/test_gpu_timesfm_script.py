"""``benchmarks/gpu_timesfm.py`` (the prepared one-shot GPU check) runs on CPU: ``--small``."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_gpu_script_smoke_on_cpu(tmp_path):
    out = tmp_path / "gpu_timesfm.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "gpu_timesfm.py"), "--device", "cpu"]
    cmd += ["--small", "--streams", "1", "--steps", "2", "--warmup", "1", "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    # 0: overhead within 10 %; 3: over it (timings of the tiny CPU config are noise)
    assert proc.returncode in (0, 3), proc.stderr
    r = json.loads(out.read_text())
    assert r["weights"] == "random" and r["small_config"] and r["parameters"] == 3_212_864
    assert r["contexts_per_step"] == 34 and r["context"] == 100 and r["horizon"] == 1
    assert r["service"]["steps"] == r["bare"]["steps"] == 2
    assert r["overhead_within_target"] == (proc.returncode == 0)
    # the bare pass is the same computation as the service's forecast
    assert r["agreement_max_abs_diff_over_std"] < 1e-4
    assert "random weights" in proc.stdout
