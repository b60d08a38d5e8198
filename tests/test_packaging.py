"""The installed distribution is the one ``fmguard`` namespace, and the engine imports without
the service's dependencies."""

import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_wheel_installs_only_the_fmguard_package(tmp_path):
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(tmp_path), str(ROOT)],
        check=True,
        capture_output=True,
    )
    [wheel] = tmp_path.glob("fmguard-*.whl")
    tops = {n.split("/")[0] for n in zipfile.ZipFile(wheel).namelist()}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"fmguard"}
    assert "fmguard/api/static/index.html" in zipfile.ZipFile(wheel).namelist()
    site = tmp_path / "site"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "-q",
            "--no-deps",
            "--target",
            str(site),
            str(wheel),
        ],
        check=True,
        capture_output=True,
    )
    probe = (
        "import importlib.util, fmguard.engine, fmguard.simulators.lti, fmguard.clients.client;"
        f"assert fmguard.engine.__file__.startswith({str(site)!r});"
        "print([n for n in ('service', 'simulators', 'clients') if importlib.util.find_spec(n)])"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe],
        cwd=tmp_path,  # not the checkout: its folders must not be importable by their own names
        env={"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin"},
        check=True,
        capture_output=True,
        text=True,
    )
    assert out.stdout.strip() == "[]"  # import service / simulators / clients: not found


def test_engine_imports_without_the_service_dependencies():
    """numpy, scipy and pydantic only: Zenoh, FastAPI, uvicorn, torch and timesfm refused."""
    probe = """
import sys
class Refuse:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in {'zenoh', 'fastapi', 'uvicorn', 'starlette', 'torch',
                                  'timesfm', 'httpx', 'prometheus_client', 'sqlite3'}:
            raise ImportError(f'{name} refused')
sys.meta_path.insert(0, Refuse())
import numpy as np
from fmguard.engine import DetectorConfig, StreamDetector
from fmguard.forecasters.ar import ARForecaster
det = StreamDetector(DetectorConfig(m=2, L=20, T_c=100))
ar = ARForecaster()
rng = np.random.default_rng(0)
for _ in range(200):
    det.step(rng.normal(size=2), ar)
print(det.phase.value)
"""
    out = subprocess.run(
        [sys.executable, "-c", probe], cwd=ROOT / "tests", capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "online"
