"""Test certificates: a CA and leaf certificates for given IP addresses, made with ``cryptography`` (for
the TLS links between test routers; nothing here is used outside the tests)."""

from __future__ import annotations

import datetime
import ipaddress
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _write(folder: Path, name: str, key: ec.EllipticCurvePrivateKey, cert: x509.Certificate) -> tuple[Path, Path]:
    key_path, cert_path = folder / f"{name}.key", folder / f"{name}.pem"
    key_path.write_bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return cert_path, key_path


def _builder(subject: x509.Name, issuer: x509.Name, key: ec.EllipticCurvePrivateKey) -> x509.CertificateBuilder:
    now = datetime.datetime.now(datetime.UTC)
    return (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(issuer)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(hours=1))
        .not_valid_after(now + datetime.timedelta(days=1))
    )


class Authority:
    """A certificate authority that signs leaf certificates for IP addresses (server and client use)."""

    def __init__(self, folder: Path, name: str) -> None:
        self.folder = folder
        self.name = name
        self.key = _key()
        subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"{name} test CA")])
        self.cert = (
            _builder(subject, subject, self.key)
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(
                x509.KeyUsage(
                    digital_signature=True,
                    key_cert_sign=True,
                    crl_sign=True,
                    content_commitment=False,
                    key_encipherment=False,
                    data_encipherment=False,
                    key_agreement=False,
                    encipher_only=False,
                    decipher_only=False,
                ),
                critical=True,
            )
            .sign(self.key, hashes.SHA256())
        )
        self.path, _ = _write(folder, f"{name}-ca", self.key, self.cert)

    def issue(self, name: str, addresses: list[str]) -> tuple[Path, Path]:
        """(certificate, key) files of a leaf certificate for ``addresses``."""
        key = _key()
        subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, addresses[0])])
        cert = (
            _builder(subject, self.cert.subject, key)
            .add_extension(
                x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address(a)) for a in addresses]),
                critical=False,
            )
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                critical=False,
            )
            .sign(self.key, hashes.SHA256())
        )
        return _write(self.folder, f"{self.name}-{name}", key, cert)


def tls_extra(ca: Path, cert: Path, key: Path, *, user: str, password: str, users: Path) -> dict:
    """A router's extra configuration: mutual TLS on its router links, user/password on every session."""
    tls = {
        "root_ca_certificate": str(ca),
        "listen_certificate": str(cert),
        "listen_private_key": str(key),
        "connect_certificate": str(cert),
        "connect_private_key": str(key),
        "enable_mtls": True,
    }
    return {
        "transport": {
            "link": {"tls": tls},
            "auth": {"usrpwd": {"user": user, "password": password, "dictionary_file": str(users)}},
        }
    }
