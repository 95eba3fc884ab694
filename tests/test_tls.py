"""Mutual TLS between hosts: certificates from `ctr keys generate`, real Zenoh links on
loopback. A host with the lab's certificate links; one with another CA's, one with none, and
a plain TCP client do not."""

from __future__ import annotations

import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from ctr_common.runtime.bus import BusConfig, open_session
from ctr_common.runtime.tls import TlsError, generate_keys, tls_settings

ROOT = Path(__file__).resolve().parents[1]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ctr_keys_generate_writes_a_ca_and_private_host_keys(tmp_path):
    out = tmp_path / "certs"
    p = subprocess.run([sys.executable, "-m", "services.cli", "keys", "generate", "--out",
                        str(out), "--host", "robot-pc=10.0.0.1,robot.lab", "--host", "box1"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    for name in ("ca.pem", "ca.key", "robot-pc.pem", "robot-pc.key", "box1.pem", "box1.key"):
        assert (out / name).is_file(), name
    for key in out.glob("*.key"):
        assert stat.S_IMODE(key.stat().st_mode) == 0o600, key
    from cryptography import x509

    cert = x509.load_pem_x509_certificate((out / "robot-pc.pem").read_bytes())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "robot.lab" in san.get_values_for_type(x509.DNSName)
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["10.0.0.1"]
    bad = subprocess.run([sys.executable, "-m", "services.cli", "keys", "generate", "--out",
                          str(out), "--host", "no spaces"], capture_output=True, text=True,
                         timeout=60, cwd=ROOT)
    assert bad.returncode == 2 and "host name" in bad.stderr
    with pytest.raises(TlsError, match="missing"):
        tls_settings(out, "nobody")


def test_only_a_host_with_the_labs_certificate_links(tmp_path):
    lab, other = tmp_path / "lab", tmp_path / "other"
    generate_keys(lab, {"robot": ["127.0.0.1"], "box": ["127.0.0.1"]})
    generate_keys(other, {"box": ["127.0.0.1"]})
    ep = f"tls/127.0.0.1:{_port()}"
    got: list[bytes] = []
    router = BusConfig(mode="router", listen=(ep,)).with_settings(tls_settings(lab, "robot"))
    client = BusConfig(mode="client", connect=(ep,))
    with open_session(router) as r:
        sub = r.declare_subscriber("t/x", lambda s: got.append(s.payload.to_bytes()))
        with open_session(client.with_settings(tls_settings(lab, "box"))) as c:
            time.sleep(0.5)
            c.put("t/x", b"over mTLS")
            deadline = time.monotonic() + 3.0
            while not got and time.monotonic() < deadline:
                time.sleep(0.05)
        strangers = {
            "another CA": client.with_settings(tls_settings(other, "box")),
            "no certificate": client.with_settings({"transport/link/tls": {
                "root_ca_certificate": str(lab / "ca.pem")}}),
            "plain TCP": BusConfig(mode="client", connect=(ep.replace("tls/", "tcp/"),)),
        }
        for label, cfg in strangers.items():
            with pytest.raises(zenoh.ZError):
                open_session(cfg)
                pytest.fail(f"{label} connected")
        sub.undeclare()
    assert got == [b"over mTLS"]
