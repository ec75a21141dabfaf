"""The car's systemd units: `systemd-analyze verify` passes, the hardening is there, and the daemon
speaks sd_notify (READY=1 after warm-up, WATCHDOG=1 only while healthy)."""

import configparser
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from edge.runtime.config import EdgeConfig
from edge.runtime.daemon import EdgeDaemon

UNITS = Path(__file__).resolve().parent.parent / "systemd"
INSTALL_PATH = "/opt/coneracer/venv/bin/coneracer"


def unit(name: str) -> configparser.ConfigParser:
    p = configparser.ConfigParser(strict=False, interpolation=None)
    p.optionxform = str
    p.read(UNITS / name)
    return p


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed (apt-get install systemd)")
@pytest.mark.parametrize("name", sorted(p.name for p in UNITS.glob("*.service")))
def test_systemd_analyze_verify_passes(tmp_path, name):
    # the unit names the install path; point it at this checkout's console script so that
    # verify checks the executable too, then verify everything else as written
    exe = Path(sys.prefix) / "bin" / "coneracer"
    assert exe.exists(), exe
    text = (UNITS / name).read_text()
    assert INSTALL_PATH in text
    (tmp_path / name).write_text(text.replace(INSTALL_PATH, str(exe)))
    r = subprocess.run(["systemd-analyze", "verify", str(tmp_path / name)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and not r.stderr.strip(), r.stderr


def test_edge_unit_is_a_hardened_notify_service_with_a_watchdog():
    s = unit("coneracer-edge.service")["Service"]
    assert s["Type"] == "notify"
    assert s["WatchdogSec"] and s["Restart"] == "on-failure"
    assert s["User"] == "coneracer"
    for key, val in (("NoNewPrivileges", "yes"), ("ProtectSystem", "strict"), ("ProtectHome", "yes"), ("PrivateTmp", "yes")):
        assert s[key] == val, key
    assert "/var/log/coneracer" in s["ReadWritePaths"]
    assert "AF_CAN" in s["RestrictAddressFamilies"]
    assert "--config /etc/coneracer/edge.toml" in s["ExecStart"]


def test_edge_unit_filters_system_calls_and_addresses_and_binds_to_the_bus():
    u = unit("coneracer-edge.service")
    s = u["Service"]
    assert s["SystemCallFilter"] == "@system-service" and s["IPAddressDeny"] == "any"
    assert s["IPAddressAllow"] == "localhost" and s["ProtectProc"] == "invisible"
    assert "sys-subsystem-net-devices-can0.device" in u["Unit"]["BindsTo"]


def _offline_security_supported() -> bool:
    if shutil.which("systemd-analyze") is None:
        return False
    r = subprocess.run(["systemd-analyze", "security", "--help"], capture_output=True, text=True, timeout=30)
    return "--offline" in r.stdout


@pytest.mark.skipif(not _offline_security_supported(),
                    reason="systemd-analyze security --offline is not available (systemd >= 250: apt-get install systemd)")
def test_edge_unit_exposure_is_at_most_2(tmp_path):
    """`systemd-analyze security` rates what a compromised daemon could reach: 10 is none of the
    sandboxing, 0 all of it; the car's unit must stay at 2.0 or below."""
    import re

    (tmp_path / "coneracer-edge.service").write_text((UNITS / "coneracer-edge.service").read_text())
    r = subprocess.run(["systemd-analyze", "security", "--offline=yes", str(tmp_path / "coneracer-edge.service")],
                       capture_output=True, text=True, timeout=60)
    m = re.search(r"Overall exposure level for coneracer-edge.service: ([0-9.]+)", r.stdout)
    assert m, r.stdout[-500:] + r.stderr[-500:]
    assert float(m.group(1)) <= 2.0, r.stdout


def test_network_units_describe_vcan0_and_can0_at_500k():
    # networkd files are not units systemd-analyze verifies; hold them to what networkd needs
    assert unit("80-vcan0.netdev")["NetDev"]["Kind"] == "vcan"
    assert unit("80-vcan0.network")["Match"]["Name"] == "vcan0"
    can0 = unit("80-can0.network")
    assert can0["Match"]["Name"] == "can0" and can0["CAN"]["BitRate"] == "500K"


def test_shipped_config_loads():
    from edge.runtime.config import load_config

    cfg = load_config(UNITS / "coneracer-edge.toml")
    assert cfg.can.channel == "can0" and cfg.clock == "wall" and cfg.log_dir == "/var/log/coneracer"
    assert all(e.startswith("tcp/127.0.0.1:") for e in cfg.zenoh.connect)


def test_daemon_sends_ready_then_watchdog_only_while_healthy(tmp_path, monkeypatch):
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(0.1)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "100000")  # ping every 50 ms
    d = EdgeDaemon(EdgeConfig(profile="rc-1-10", log_dir=None), can_spec="virtual:notify-test")
    th = threading.Thread(target=d.run, kwargs={"duration_s": 1.5})
    th.start()
    got = []
    t0 = time.monotonic()
    tripped = None
    while th.is_alive() or time.monotonic() - t0 < 0.2:
        try:
            got.append((time.monotonic(), sock.recv(256).decode()))
        except socket.timeout:
            pass
        if tripped is None and time.monotonic() - t0 > 0.6:
            d.core.sup.trip(0.0, "test fault")
            tripped = time.monotonic()
        if not th.is_alive() and time.monotonic() - t0 > 2.0:
            break
    th.join()
    sock.close()
    msgs = [m for _, m in got]
    assert msgs[0] == "READY=1"
    before = [m for t, m in got if t < tripped and m == "WATCHDOG=1"]
    after = [m for t, m in got if t > tripped + 0.1 and m == "WATCHDOG=1"]
    assert len(before) >= 5
    assert after == []  # a latched fault stops the pings: systemd restarts a daemon that stopped being healthy
    assert msgs[-1] == "STOPPING=1"


def test_ground_station_drop_in_only_lets_a_subnet_in():
    """The drop-in for a car with [ground] listen adds one IPAddressAllow and relaxes nothing else."""
    p = configparser.ConfigParser(strict=False, interpolation=None)
    p.optionxform = str
    p.read(UNITS / "coneracer-edge.service.d" / "ground-station.conf")
    assert p.sections() == ["Service"] and list(p["Service"]) == ["IPAddressAllow"]
    import ipaddress

    net = ipaddress.ip_network(p["Service"]["IPAddressAllow"])
    assert net.is_private and not net.is_loopback and net.prefixlen >= 16
