"""What a benchmark result says about where it came from: the CPU, and code of a git ref.

Imported by the benchmark scripts (run as ``python benchmarks/<script>.py``, which puts this
folder on ``sys.path``).
"""

import io
import subprocess
import tarfile
from pathlib import Path

from lerobot_arvrm.precision import cpu_name  # noqa: F401  (the benchmarks' CPU name is the package's)

ROOT = Path(__file__).resolve().parents[1]


def src_at(ref: str, tmp: Path) -> Path:
    """This repository's ``src`` as of git ref ``ref``, extracted under ``tmp`` (for ``PYTHONPATH``)."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", ref, "src"], capture_output=True, check=True)
    with tarfile.open(fileobj=io.BytesIO(archive.stdout)) as tar:
        tar.extractall(tmp / "baseline", filter="data")
    return tmp / "baseline" / "src"
