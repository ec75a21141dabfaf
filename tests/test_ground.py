"""The ground station link (edge/runtime/ground.py): TLS with the car's certificate and user/password, on
loopback with a self-signed CA made here; the config refuses every weaker set-up in one line."""

from __future__ import annotations

import datetime
import ipaddress
import json
import socket
import threading
from dataclasses import replace

import pytest

from edge.errors import ConeracerError
from edge.runtime.config import EdgeConfig, GroundConfig, check, load_config

zenoh = pytest.importorskip("zenoh")
x509 = pytest.importorskip("cryptography.x509")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """A CA, the car's certificate for 127.0.0.1 signed by it, a users file and a password file."""
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    d = tmp_path_factory.mktemp("pki")
    now = datetime.datetime.now(datetime.timezone.utc)

    def name(cn):
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def cert(subject, key, issuer, issuer_key, ca: bool):
        b = (x509.CertificateBuilder().subject_name(name(subject)).issuer_name(name(issuer)).public_key(key.public_key())
             .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
             .not_valid_after(now + datetime.timedelta(days=1))
             .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
        if not ca:
            b = b.add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), critical=False)
        return b.sign(issuer_key, hashes.SHA256()).public_bytes(serialization.Encoding.PEM)

    ca_key, car_key, rogue_key = (ec.generate_private_key(ec.SECP256R1()) for _ in range(3))
    (d / "ca.pem").write_bytes(cert("test ca", ca_key, "test ca", ca_key, True))
    (d / "rogue-ca.pem").write_bytes(cert("rogue ca", rogue_key, "rogue ca", rogue_key, True))
    (d / "car.pem").write_bytes(cert("car", car_key, "test ca", ca_key, False))
    (d / "car.key").write_bytes(car_key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                                      serialization.NoEncryption()))
    users = d / "users.txt"
    users.write_text("pit:correct-horse-battery\n")
    users.chmod(0o600)
    (d / "pw.txt").write_text("correct-horse-battery\n")
    (d / "bad-pw.txt").write_text("wrong-horse-battery\n")
    return d


def ground(pki, port) -> GroundConfig:
    return GroundConfig(listen=f"tls/127.0.0.1:{port}", certificate=str(pki / "car.pem"),
                        private_key=str(pki / "car.key"), users=str(pki / "users.txt"))


@pytest.mark.parametrize("field,value,says", [
    ("listen", "tcp/192.168.1.10:7448", "TLS only"),
    ("listen", "tls/car.local:7448", "not an IP address"),
    ("listen", "tls/0.0.0.0:7448", "not one interface"),
    ("listen", "tls/127.0.0.1:0", "port '0'"),
    ("certificate", None, "[ground] certificate: required"),
    ("users", None, "[ground] users: required"),
    ("certificate", "/nonexistent.pem", "is not a file"),
    ("private_key", "CAR_PEM", "no PEM 'PRIVATE KEY'"),
])
def test_a_weak_or_broken_ground_setup_is_refused(pki, field, value, says):
    value = str(pki / "car.pem") if value == "CAR_PEM" else value
    g = replace(ground(pki, 7448), **{field: value})
    with pytest.raises(ConeracerError) as e:
        check(replace(EdgeConfig(), ground=g))
    assert says in str(e.value) and len(str(e.value).splitlines()) == 1


def test_users_file_is_checked_and_never_echoes_a_password(pki, tmp_path):
    users = tmp_path / "u.txt"
    for text, mode, says in (("pit:short\n", 0o600, "shorter than 12"), ("no colon here\n", 0o600, "want user:password"),
                             ("\n", 0o600, "lists no user"), ("pit:correct-horse-battery\n", 0o644, "chmod 600")):
        users.write_text(text)
        users.chmod(mode)
        with pytest.raises(ConeracerError) as e:
            check(replace(EdgeConfig(), ground=replace(ground(pki, 7448), users=str(users))))
        assert says in str(e.value) and "short" not in str(e.value).replace("shorter", ""), str(e.value)
    # a key given without listen is a mistake, not an ignored line
    f = tmp_path / "edge.toml"
    f.write_text(f'[ground]\ncertificate = "{pki / "car.pem"}"\n')
    with pytest.raises(ConeracerError, match=r"\[ground\] certificate: set without \[ground\] listen"):
        load_config(f)


def _daemon(pki, port):
    from edge.runtime.daemon import EdgeDaemon

    cfg = replace(EdgeConfig(), profile="rc-1-10", log_dir=None, ground=ground(pki, port))
    d = EdgeDaemon(check(cfg), can_spec=f"virtual:ground-{port}")
    t = threading.Thread(target=d.run, daemon=True)
    t.start()
    return d, t


def test_ground_station_watches_and_stops_the_car_over_tls(pki, capsys):
    from edge.cli import main

    port = free_port()
    d, t = _daemon(pki, port)
    try:
        base = ["--connect", f"tls/127.0.0.1:{port}", "--ca", str(pki / "ca.pem"), "--user", "pit", "--car", "sim"]
        assert main(["ground", "watch", *base, "--password-file", str(pki / "pw.txt"), "--count", "3", "--json"]) == 0
        lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
        assert len(lines) == 3 and {x["topic"] for x in lines} <= {"health", "state/pose"}
        assert any(x["topic"] == "health" and "as_state" in x["msg"] for x in lines)
        # a wrong password, or a car certificate not from the station's CA: nothing comes through
        for args in ([*base, "--password-file", str(pki / "bad-pw.txt")],
                     [*base[:2], "--ca", str(pki / "rogue-ca.pem"), *base[4:], "--password-file", str(pki / "pw.txt")]):
            assert main(["ground", "watch", *args, "--count", "1", "--timeout", "3"]) == 2
            assert "no telemetry from car/sim" in capsys.readouterr().err
        assert d.core.sup.fault is None
        assert main(["ground", "estop", *base, "--password-file", str(pki / "pw.txt")]) == 0
        for _ in range(200):
            if d.core.sup.fault is not None:
                break
            threading.Event().wait(0.02)
        assert d.core.sup.fault == "remote_estop"
    finally:
        d.stop()
        t.join(timeout=10)


def test_plain_tcp_to_the_ground_port_gets_nothing(pki):
    """The TLS port does not speak plain zenoh/TCP: a peer without TLS learns nothing."""
    from edge.runtime.zenoh_io import Keys, make_config

    port = free_port()
    d, t = _daemon(pki, port)
    got = []
    try:
        s = zenoh.open(make_config(connect=[f"tcp/127.0.0.1:{port}"]))
        s.declare_subscriber(Keys("sim").health, lambda smp: got.append(1))
        threading.Event().wait(1.5)
        s.close()
        assert got == []
    finally:
        d.stop()
        t.join(timeout=10)
