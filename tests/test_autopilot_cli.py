"""lauv-autopilot's command line: arguments -> frozen ServiceConfig, bad values -> exit 2."""

from __future__ import annotations

from pathlib import Path

import pytest

from autopilot.__main__ import parse_config


def test_defaults_are_px4_sitl_links(tmp_path):
    config, level = parse_config(["--sim", "udp://127.0.0.1:5760", "--state-dir", str(tmp_path)])
    assert [str(u) for u in config.gcs] == ["udpin://127.0.0.1:0", "udpout://127.0.0.1:14550"]
    assert config.sim.port == 5760 and config.lockstep and config.sysid == 1 and level == "INFO"
    assert config.state_dir == Path(tmp_path)
    assert config.param_overrides() == {"SYSID_THISMAV": 1.0}  # only what was given


def test_options_become_parameter_overrides(tmp_path):
    config, _ = parse_config([
        "--sim", "udp://localhost:5760", "--gcs", "udpin://127.0.0.1:0", "--gcs", "udpout://[::1]:14551",
        "--sysid", "7", "--particles", "500", "--vehicle-depth", "12.5", "--gcs-failsafe", "surface",
        "--gcs-timeout", "3", "--sim-timeout", "0.5", "--realtime", "--seed", "9", "--state-dir", str(tmp_path),
    ])
    assert not config.lockstep and config.seed == 9 and len(config.gcs) == 2
    assert config.param_overrides() == {
        "SYSID_THISMAV": 7.0, "PF_PARTICLES": 500.0, "NAV_DEPTH": 12.5, "FS_GCS_ENABLE": 1.0,
        "FS_GCS_TIMEOUT": 3.0, "FS_SIM_TIMEOUT": 0.5,
    }


@pytest.mark.parametrize("argv", [
    [],  # --sim is required
    ["--sim", "udp://192.168.1.2:5760"],  # not loopback
    ["--sim", "udpin://127.0.0.1:5760"],  # wrong scheme for the simulator
    ["--sim", "udp://127.0.0.1:5760", "--gcs", "tcp://127.0.0.1:5760"],
    ["--sim", "udp://127.0.0.1:5760", "--gcs", "udpout://127.0.0.1:0"],
    ["--sim", "udp://127.0.0.1:5760", "--sysid", "0"],
    ["--sim", "udp://127.0.0.1:5760", "--sim-timeout", "nan"],
    ["--sim", "udp://127.0.0.1:5760", "--lockstep", "--realtime"],
])
def test_bad_arguments_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        parse_config(argv)
    assert exc.value.code == 2


def test_remote_addresses_need_allow_remote(tmp_path):
    config, _ = parse_config(["--sim", "udp://192.168.1.2:5760", "--allow-remote", "--gcs", "udpout://10.0.0.5:14550",
                              "--state-dir", str(tmp_path)])
    assert config.sim.host == "192.168.1.2" and config.allow_remote
