"""The wheel: one top-level name, `rlguard`, carrying its partitions and checkpoints, and a
`rlguard demo` that runs from a venv holding only that wheel, outside the repository."""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import tomllib
import venv
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PRODUCT = ("protocol", "monitor", "simulators", "services", "evaluation")


def test_pyproject_lists_every_subpackage() -> None:
    config = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    on_disk = {"rlguard"} | {
        "rlguard." + ".".join(init.parent.relative_to(REPO).parts)
        for top in PRODUCT
        for init in (REPO / top).rglob("__init__.py")
        if "__pycache__" not in init.parts
    }
    assert set(config["packages"]) == on_disk
    assert config["package-dir"] == {"rlguard": "rlguard", **{f"rlguard.{t}": t for t in PRODUCT}}


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w", str(out),
                    str(REPO)], check=True, cwd=out, timeout=600)
    (built,) = out.glob("rlguard-*.whl")
    return built


def test_the_node_runner_loads_without_torch() -> None:
    """A monitor node scores with numpy: torch (the victims' networks) loads only with a
    proxy or victim node that holds a victim, not with the runner every node starts from."""
    code = ("import sys, rlguard.services.runner, rlguard.services.nodes.monitor_node; "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120)
    assert out.stdout.strip() == "False"


def test_wheel_top_level_is_rlguard_alone(wheel: Path) -> None:
    with zipfile.ZipFile(wheel) as archive:
        names = archive.namelist()
    tops = {name.split("/", 1)[0] for name in names}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"rlguard"}
    # The demo's partitions and victims travel with the package.
    assert "rlguard/monitor/partitions/acrobot.npz" in names
    assert any(n.startswith("rlguard/simulators/checkpoints/acrobot.") for n in names)
    assert not any(n.startswith(("tests/", "benchmarks/", "rlguard/tests/")) for n in names)


def test_demo_from_a_venv_holding_only_the_wheel(wheel: Path, tmp_path: Path) -> None:
    # The new venv has no rlguard but the wheel's; its third-party dependencies are borrowed from
    # this interpreter's site-packages (read as plain paths: no .pth of ours is processed there).
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    python = env_dir / "bin" / "python"
    site = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()"
                                "['purelib'])"], check=True, capture_output=True, text=True
                               ).stdout.strip())
    (site / "borrowed-deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "--quiet",
                    "--no-deps", str(wheel)], check=True, timeout=300)
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    where = subprocess.run([str(python), "-c", "import rlguard.monitor, rlguard; "
                            "print(rlguard.monitor.__file__); print(rlguard.MonitoredEnv)"],
                           check=True, capture_output=True, text=True, cwd=work, env=env)
    assert where.stdout.startswith(str(site)), where.stdout
    for name in PRODUCT:  # none of the old top-level names is importable from the wheel
        probe = subprocess.run([str(python), "-c", f"import {name}"], capture_output=True,
                               cwd=work, env=env)
        assert probe.returncode != 0, name
    demo = subprocess.run([str(env_dir / "bin" / "rlguard"), "demo", "--clean-episodes", "2",
                           "--attack-episodes", "1", "--json", "summary.json"],
                          capture_output=True, text=True, cwd=work, env=env, timeout=300)
    assert demo.returncode == 0, demo.stderr[-2000:]
    assert (work / "summary.json").is_file()
