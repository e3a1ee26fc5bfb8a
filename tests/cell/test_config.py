"""Config loading, overrides and errors that name the field."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import pytest

from cell.config import ConfigError, load_config


def test_default_loads_and_matches_design() -> None:
    cfg = load_config()
    assert cfg.cell.id == "demo"
    assert cfg.bus.listen == ["tcp/127.0.0.1:7447"]
    assert cfg.placement.mode == "bin"
    assert cfg.pellet.diameter == pytest.approx(0.020)


def test_file_and_set_overrides(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text('[sim]\npellets = 7\n[cell]\nid = "line2"\n')
    cfg = load_config(f, ["sim.seed=42", "placement.mode=hole", "robot.home=[0,0,0,-1,0,1,0]"])
    assert (cfg.sim.pellets, cfg.cell.id, cfg.sim.seed) == (7, "line2", 42)
    assert cfg.placement.mode == "hole"
    assert cfg.robot.home[3] == -1


@pytest.mark.parametrize(
    ("assignment", "field"),
    [
        ("sim.pellets=-3", "sim.pellets"),
        ("placement.mode=drawer", "placement.mode"),
        ("robot.max_velocity=[1,2]", "robot.max_velocity"),
        ("robot.max_jerk=[1,1,1,1,1,1,0]", "robot.max_jerk"),
        ("sim.mix.standing=nan", "sim.mix.standing"),
        ("bogus.key=1", "bogus"),
        ("robot.workspace.min=[1,1,1]", "robot.workspace"),
        ("cell.id='bad id!'", "cell.id"),
        ("bus.listen=['tcp/127.0.0.1:99999']", "bus.listen.0"),
        ("bus.connect='tcp/localhost'", "bus.connect.0"),
        ("bus.listen='carrier-pigeon/coop:1'", "bus.listen.0"),
        ("bus.peer_listen=[7447]", "bus.peer_listen.0"),
    ],
)
def test_bad_values_name_the_field(assignment: str, field: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(sets=[assignment])
    assert info.value.field == field


@pytest.mark.parametrize(
    ("assignment", "old", "new"),
    [
        ("sim.holes=8", "sim.holes", "layout.hole_count"),
        ("sim.hole_pitch=0.05", "sim.hole_pitch", "layout.hole_pitch"),
        ("sim.changeover_height=0.05", "sim.changeover_height", "layout.changeover_height"),
        ("sim.layout.bin=[0.1,0.3]", "sim.layout.bin", "layout.bin"),
        ("sim.layout.bogus=1", "sim.layout", "layout"),
    ],
)
def test_moved_keys_name_old_and_new(assignment: str, old: str, new: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(sets=[assignment])
    assert info.value.field == old
    assert str(info.value) == f"{old}: moved to {new}"


def test_layout_section() -> None:
    cfg = load_config(sets=["layout.hole_count=8", "layout.bin=[0.1,0.3]"])
    assert (cfg.layout.hole_count, cfg.layout.bin) == (8, [0.1, 0.3])
    with pytest.raises(ConfigError, match="layout.hole_count") as info:
        load_config(sets=["layout.holes=8"])  # the centre, not the count
    assert info.value.field == "layout.holes"


def test_bad_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[sim\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
    with pytest.raises(ConfigError, match="is a directory") as info:
        load_config(tmp_path)
    assert info.value.field == "--config"
    latin = tmp_path / "latin1.toml"
    latin.write_bytes("[cell]\nid = 'caf\xe9'\n".encode("latin-1"))
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_config(latin)


def test_a_single_endpoint_may_be_a_plain_string() -> None:
    cfg = load_config(sets=["bus.listen=tcp/127.0.0.1:7450", "bus.connect='tcp/10.0.0.2:7447'"])
    assert cfg.bus.listen == ["tcp/127.0.0.1:7450"] and cfg.bus.connect == ["tcp/10.0.0.2:7447"]


def test_cli_exits_2_naming_the_field() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "cell.cli", "sim", "--set", "sim.physics_hz=5"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert "sim.physics_hz" in proc.stderr


@pytest.mark.parametrize("how", [["run", "--set", "bus.listen=tcp/127.0.0.1:{port}"],
                                 ["router", "--listen", "tcp/127.0.0.1:{port}"]])
def test_cli_exits_2_in_one_line_when_the_listen_port_is_taken(how: list[str]) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        proc = subprocess.run(
            [sys.executable, "-m", "cell.cli", *(a.format(port=port) for a in how)],
            capture_output=True, text=True, timeout=60,
        )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    (line,) = [x for x in proc.stderr.splitlines() if x.startswith("cell:")]
    assert f"tcp/127.0.0.1:{port}" in line and "in use" in line


def test_cli_endpoint_flags_are_checked_by_name() -> None:
    proc = subprocess.run([sys.executable, "-m", "cell.cli", "router", "--listen", "tcp/1.2.3:x"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "bus.listen" in proc.stderr and "tcp/1.2.3:x" in proc.stderr


def test_cli_bench_refuses_unknown_modes() -> None:
    proc = subprocess.run([sys.executable, "-m", "cell.cli", "bench", "--modes", "bni"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "--modes: 'bni'" in proc.stderr


def test_cli_help_lists_commands() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "cell.cli", "--help"], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0
    for command in ("sim", "bench", "monitor"):
        assert command in proc.stdout
