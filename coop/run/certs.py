"""`coop certs TOPOLOGY --out DIR`: a certificate authority and one key and CA-signed
certificate per process of a run (coop.wire.tls names them), made with the `cryptography`
package.

Keys are ECDSA P-256 (PKCS#8 PEM, mode 0600); certificates X.509 v3, SHA-256: the CA's is
self-signed, a CA for end-entity certificates only (path length 0); each process's has its name
as subject CN, key usage digital signature, extended key usage both TLS server and client (the
router accepts links, the others open them; one certificate serves both), and subject
alternative names localhost, 127.0.0.1 and ::1 plus every `--host` (what a client checks the
router's certificate against: the host of the endpoint it dials).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from coop.core.errors import ConfigError
from coop.wire import tls

DEFAULT_DAYS = 365  # [days] how long the certificates are valid
CLOCK_SKEW = dt.timedelta(hours=1)  # certificates are valid from this long before now
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
_DNS_RE = re.compile(r"^(?=.{1,253}$)([A-Za-z0-9_]([A-Za-z0-9_-]{0,61}[A-Za-z0-9])?\.?)+$")


@dataclass(frozen=True)
class Made:
    """What make_certs wrote: the directory and the processes with a certificate."""

    directory: Path
    processes: tuple[str, ...]


def parse_host(host: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | str:
    """An IP address, or a DNS name as given; ConfigError for anything else."""
    try:
        return ipaddress.ip_address(host)
    except ValueError:
        pass
    if not _DNS_RE.match(host):
        raise ConfigError(f"--host '{host}' is neither an IP address nor a DNS name")
    return host


def make_certs(
    processes: Sequence[str],
    out: str | os.PathLike[str],
    *,
    hosts: Sequence[str] = (),
    days: int = DEFAULT_DAYS,
    force: bool = False,
    now: dt.datetime | None = None,
) -> Made:
    """Write a CA and a key and certificate per process into `out` (module docstring).

    Raises:
        ConfigError: `out` exists and is not an empty directory (without `force`), a host
            that is not an IP address or DNS name, `days` < 1.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    if days < 1:
        raise ConfigError(f"--days must be at least 1, got {days}")
    names = [parse_host(h) for h in (*LOOPBACK_NAMES, *hosts)]
    root = Path(out)
    if root.exists() and not root.is_dir():
        raise ConfigError(f"--out {root}: exists and is not a directory")
    if root.is_dir() and any(root.iterdir()) and not force:
        raise ConfigError(f"--out {root}: not empty (--force overwrites its certificates)")
    root.mkdir(parents=True, exist_ok=True)
    now = now or dt.datetime.now(dt.UTC)
    start, end = now - CLOCK_SKEW, now + dt.timedelta(days=days)
    sha256 = hashes.SHA256()
    san = x509.SubjectAlternativeName(
        [x509.DNSName(n) if isinstance(n, str) else x509.IPAddress(n) for n in dict.fromkeys(names)]
    )

    def subject(cn: str) -> x509.Name:
        return x509.Name(
            [
                x509.NameAttribute(NameOID.ORGANIZATION_NAME, "coop"),
                x509.NameAttribute(NameOID.COMMON_NAME, cn),
            ]
        )

    def write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
        pem = key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
        if path.exists():
            path.unlink()  # a new file, so the mode below holds even over an old key
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write(pem)

    def write_cert(path: Path, cert: x509.Certificate) -> None:
        path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))

    def builder(
        name: x509.Name, key: ec.EllipticCurvePrivateKey, ca: bool
    ) -> x509.CertificateBuilder:
        """A certificate of `name` for `key`, issued by the CA, valid start..end: the CA's (signs
        certificates only) or a process's (signs its TLS handshakes only)."""
        return (
            x509.CertificateBuilder()
            .subject_name(name)
            .issuer_name(ca_name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start)
            .not_valid_after(end)
            .add_extension(
                x509.BasicConstraints(ca=ca, path_length=0 if ca else None), critical=True
            )
            .add_extension(
                x509.KeyUsage(
                    digital_signature=not ca,
                    content_commitment=False,
                    key_encipherment=False,
                    data_encipherment=False,
                    key_agreement=False,
                    key_cert_sign=ca,
                    crl_sign=ca,
                    encipher_only=False,
                    decipher_only=False,
                ),
                critical=True,
            )
        )

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = subject("coop-ca")
    ca_ski = x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key())
    ca_cert = (
        builder(ca_name, ca_key, ca=True).add_extension(ca_ski, critical=False).sign(ca_key, sha256)
    )
    write_key(root / tls.CA_KEY, ca_key)
    write_cert(root / tls.CA_CERT, ca_cert)
    aki = x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski)
    for process in processes:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            builder(subject(tls.common_name(process)), key, ca=False)
            .add_extension(
                x509.ExtendedKeyUsage(
                    [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
                ),
                critical=False,
            )
            .add_extension(san, critical=False)
            .add_extension(
                x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False
            )
            .add_extension(aki, critical=False)
            .sign(ca_key, sha256)
        )
        write_key(root / tls.key_name(process), key)
        write_cert(root / tls.cert_name(process), cert)
    return Made(root, tuple(processes))
