"""What a benchmark result says about where it came from: the CPU, and code of a git ref.

Imported by the benchmark scripts (run as ``python benchmarks/<script>.py``, which puts this
folder on ``sys.path``).
"""

import io
import subprocess
import tarfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def cpu_name() -> str:
    """The CPU's model name, as ``/proc/cpuinfo`` gives it."""
    with open("/proc/cpuinfo") as f:
        return next((line.split(":", 1)[1].strip() for line in f if "model name" in line), "?")


def src_at(ref: str, tmp: Path) -> Path:
    """This repository's ``src`` as of git ref ``ref``, extracted under ``tmp`` (for ``PYTHONPATH``)."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", ref, "src"], capture_output=True, check=True)
    with tarfile.open(fileobj=io.BytesIO(archive.stdout)) as tar:
        tar.extractall(tmp / "baseline", filter="data")
    return tmp / "baseline" / "src"
