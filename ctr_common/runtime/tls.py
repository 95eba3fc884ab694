"""Mutual TLS for a bus that spans hosts: a lab's own certificate authority and one
certificate per host (``ctr keys generate``), and the Zenoh settings that use them.

With ``[bus] tls_dir`` set and ``tls/`` endpoints, every link is TLS 1.3 with certificates
checked both ways (mTLS): a host without a certificate of the lab's CA cannot open a link,
and the traffic (the run's passwords included) is encrypted. A host's certificate names the
host (common name) and the addresses it is reached at (subject alternative names), which a
connecting node checks (``verify_name_on_connect``). The run's passwords and access control
(:mod:`ctr_common.runtime.security`) still apply on top.

Files in the folder: ``ca.pem`` (the CA's certificate, to every host), ``ca.key`` (its key:
keep it off the robot's network), ``<host>.pem`` and ``<host>.key`` (each host's own; the
keys are written 0600).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
from pathlib import Path

from ctr_common.runtime.security import write_private

__all__ = ["TlsError", "generate_keys", "tls_settings"]


class TlsError(ValueError):
    """A certificate folder is missing a file, or a host has no certificate in it."""


def generate_keys(folder: Path, hosts: dict[str, list[str]], days: int = 825) -> list[Path]:
    """A CA and one certificate per host in ``folder``. ``hosts`` maps a host name (its
    certificate's common name, letters, digits, '-' and '_') to the addresses it is reached
    at (IPs or DNS names; the name itself is always included). An existing CA in the folder
    is reused, so hosts can be added later. Returns the files written."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    if not hosts:
        raise TlsError("ctr keys generate: name at least one host")
    for name in hosts:
        if not name or not all(c.isalnum() or c in "-_" for c in name) or name == "ca":
            raise TlsError(f"host name {name!r}: letters, digits, '-' and '_' only (not 'ca')")
    folder.mkdir(parents=True, exist_ok=True)
    now = dt.datetime.now(dt.UTC)
    pem = serialization.Encoding.PEM
    ca_key_path, ca_path = folder / "ca.key", folder / "ca.pem"
    written = []
    if ca_key_path.exists() and ca_path.exists():
        ca_key = serialization.load_pem_private_key(ca_key_path.read_bytes(), None)
        ca = x509.load_pem_x509_certificate(ca_path.read_bytes())
    else:
        ca_key = ec.generate_private_key(ec.SECP256R1())
        ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "ctr lab CA")])
        ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
              .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
              .not_valid_before(now - dt.timedelta(minutes=5))
              .not_valid_after(now + dt.timedelta(days=days))
              .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
              .add_extension(x509.KeyUsage(
                  digital_signature=True, key_cert_sign=True, crl_sign=True,
                  content_commitment=False, key_encipherment=False, data_encipherment=False,
                  key_agreement=False, encipher_only=False, decipher_only=False),
                  critical=True)
              .sign(ca_key, hashes.SHA256()))
        write_private(ca_key_path, ca_key.private_bytes(
            pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))
        ca_path.write_bytes(ca.public_bytes(pem))
        written += [ca_path, ca_key_path]
    for name, addresses in hosts.items():
        sans: list[x509.GeneralName] = []
        for a in dict.fromkeys([name, *addresses]):
            try:
                sans.append(x509.IPAddress(ipaddress.ip_address(a)))
            except ValueError:
                sans.append(x509.DNSName(a))
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
                .issuer_name(ca.subject).public_key(key.public_key())
                .serial_number(x509.random_serial_number())
                .not_valid_before(now - dt.timedelta(minutes=5))
                .not_valid_after(now + dt.timedelta(days=days))
                .add_extension(x509.SubjectAlternativeName(sans), critical=False)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]),
                               critical=False)
                .sign(ca_key, hashes.SHA256()))
        write_private(folder / f"{name}.key", key.private_bytes(
            pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))
        (folder / f"{name}.pem").write_bytes(cert.public_bytes(pem))
        written += [folder / f"{name}.pem", folder / f"{name}.key"]
    return written


def tls_settings(folder: Path, host: str) -> dict[str, object]:
    """Zenoh settings (path -> value) for ``host``'s node: its certificate for the links it
    accepts and the links it opens, the lab's CA to check the far end, both ways."""
    folder = Path(folder)
    files = {"ca": folder / "ca.pem", "cert": folder / f"{host}.pem",
             "key": folder / f"{host}.key"}
    missing = [str(p) for p in files.values() if not p.is_file()]
    if missing:
        raise TlsError(f"TLS host {host!r}: missing {', '.join(missing)} (ctr keys generate "
                       f"--out {folder} --host {host}=ADDRESS)")
    return {"transport/link/tls": {
        "root_ca_certificate": str(files["ca"]),
        "listen_certificate": str(files["cert"]), "listen_private_key": str(files["key"]),
        "connect_certificate": str(files["cert"]), "connect_private_key": str(files["key"]),
        "enable_mtls": True, "verify_name_on_connect": True}}
