"""The package as a wheel: the configs ship inside it, an install of it runs, and the policy's
import leaves the data tooling alone."""

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from lerobot_arvrm.config_files import config_names, config_path, main

ROOT = Path(__file__).resolve().parents[1]
# Modules of the data tooling that `import lerobot_policy_arvrm` (every LeRobot CLI start) must not load.
DATA_TOOLING = (
    "mediapipe", "ray", "mujoco", "metaworld", "faiss", "matplotlib",
    "lerobot_arvrm.human.corpus", "lerobot_arvrm.human.convert", "lerobot_arvrm.human.mediapipe_estimator",
    "lerobot_arvrm.human.clips", "lerobot_arvrm.human.video",
)  # fmt: skip


def _run(*cmd, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, **kw)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    pytest.importorskip("hatchling")  # the test extra installs the build backend: no index needed
    out = tmp_path_factory.mktemp("wheel")
    build = _run(sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out), str(ROOT))
    assert build.returncode == 0, build.stderr
    return next(out.glob("lerobot_policy_arvrm-*.whl"))


def test_the_wheel_holds_every_config_of_the_checkout(wheel):
    shipped = {n.removeprefix("lerobot_arvrm/configs/") for n in zipfile.ZipFile(wheel).namelist() if n.startswith("lerobot_arvrm/configs/")}
    in_checkout = {str(p.relative_to(ROOT / "configs")) for p in (ROOT / "configs").rglob("*") if p.is_file()}
    assert {"policy/arvrm_small_cpu.json", "env/metaworld_mt10.json", "env/README.md"} <= in_checkout
    assert shipped == in_checkout


def test_an_install_of_the_wheel_finds_its_configs(wheel, tmp_path):
    site = tmp_path / "site"
    install = _run(sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), str(wheel))
    assert install.returncode == 0, install.stderr
    env = {**os.environ, "PYTHONPATH": str(site)}  # the install, not the checkout
    probe = _run(
        sys.executable, "-c",
        "import json, lerobot_arvrm, lerobot_arvrm.pipeline as p; "
        "print(json.dumps([lerobot_arvrm.__file__, str(p.SMALL_CPU_CONFIG), p.SMALL_CPU_CONFIG.is_file()]))",
        env=env,
    )  # fmt: skip
    assert probe.returncode == 0, probe.stderr
    module, config, exists = json.loads(probe.stdout)
    assert module.startswith(str(site)) and config.startswith(str(site)) and exists
    printed = _run(str(site / "bin" / "arvrm-config"), "arvrm_small_cpu", env=env)
    assert printed.stdout.strip() == config
    demo = _run(str(site / "bin" / "arvrm-demo"), "--help", env=env)
    assert demo.returncode == 0 and "--config" in demo.stdout, demo.stderr


def test_config_names_paths_and_errors(capsys):
    files = sorted((ROOT / "configs").glob("*/*.json"))
    assert len(config_names()) == len(files)  # names are unique across policy/ and env/
    assert config_path("arvrm_small_cpu") == config_path("policy/arvrm_small_cpu.json") == config_names()["arvrm_small_cpu"]
    assert config_path("metaworld_mt10").parent.name == "env"
    assert main(["arvrm_tiny"]) == 2
    assert "no shipped config 'arvrm_tiny'" in (err := capsys.readouterr().err) and "arvrm_small_cpu" in err
    assert main(["--list"]) == 0 and str(config_path("arvrm_paper")) in capsys.readouterr().out


def test_policy_import_leaves_the_data_tooling_out():
    probe = _run(sys.executable, "-c", "import json, sys, lerobot_policy_arvrm; print(json.dumps(sorted(sys.modules)))")
    assert probe.returncode == 0, probe.stderr
    loaded = json.loads(probe.stdout)
    pulled = [m for m in loaded if any(m == t or m.startswith(t + ".") for t in DATA_TOOLING)]
    assert pulled == []
    assert "lerobot_arvrm.modeling_arvrm" in loaded  # the policy itself did load


def test_every_console_command_prints_its_help():
    # argparse formats help text with %: a field docstring with a bare "%" broke --help once.
    import importlib
    import tomllib
    from pathlib import Path

    scripts = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"]["scripts"]
    for name, target in scripts.items():
        module, func = target.split(":")
        with pytest.raises(SystemExit) as exit_info:
            getattr(importlib.import_module(module), func)(["--help"])
        assert exit_info.value.code == 0, name
