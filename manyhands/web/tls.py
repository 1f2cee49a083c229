"""A cached self-signed certificate, because browsers give the camera only to https pages (or localhost).

A phone opening ``https://<laptop>:8765/camera`` sees a warning for it once
(there is no authority to vouch for a laptop on a local network); the server
prints how to accept it. The certificate and key are made once and kept in
``~/.cache/manyhands/web`` (key readable by the owner only), so an accepted
certificate stays accepted across runs; a new one is made when the machine's
addresses change or it is about to expire.
"""

from __future__ import annotations

import datetime as _dt
import ipaddress
import os
import socket
import ssl
from pathlib import Path

from manyhands.perception.hand_model_file import default_cache_dir

VALID_DAYS = 365


def local_addresses() -> list[str]:
    """This machine's IPv4 addresses other than loopback (what a phone on the same network dials)."""
    found: set[str] = set()
    try:
        for info in socket.getaddrinfo(socket.gethostname(), None, socket.AF_INET):
            found.add(str(info[4][0]))
    except OSError:
        pass
    found.update(_interface_addresses())
    return sorted(a for a in found if not ipaddress.ip_address(a).is_loopback)


def _interface_addresses() -> set[str]:
    # Where the host name does not resolve to the network address (common), ask each interface (Linux).
    try:
        import fcntl
        import struct
    except ImportError:
        return set()
    out: set[str] = set()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        for _, name in socket.if_nameindex():
            try:
                packed = fcntl.ioctl(probe.fileno(), 0x8915, struct.pack("256s", name[:15].encode()))  # SIOCGIFADDR
            except OSError:
                continue
            out.add(socket.inet_ntoa(packed[20:24]))
    return out


def ensure_certificate(cache_dir: Path | None = None, addresses: list[str] | None = None) -> tuple[Path, Path]:
    """(cert.pem, key.pem) for localhost and ``addresses``: the cached pair if it still fits, else a new one."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    folder = Path(cache_dir) if cache_dir is not None else default_cache_dir() / "web"
    folder.mkdir(parents=True, exist_ok=True)
    cert_path, key_path = folder / "cert.pem", folder / "key.pem"
    wanted = sorted(set(["127.0.0.1"] + list(addresses if addresses is not None else local_addresses())))
    now = _dt.datetime.now(_dt.UTC)
    if cert_path.is_file() and key_path.is_file():
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        have = sorted(str(ip) for ip in san.get_values_for_type(x509.IPAddress))
        if set(wanted) <= set(have) and cert.not_valid_after_utc - now > _dt.timedelta(days=7):
            return cert_path, key_path
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "manyhands console")])
    alt = [x509.DNSName("localhost")] + [x509.IPAddress(ipaddress.ip_address(a)) for a in wanted]
    cert = (
        x509.CertificateBuilder()
        .subject_name(name).issuer_name(name).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - _dt.timedelta(minutes=5)).not_valid_after(now + _dt.timedelta(days=VALID_DAYS))
        .add_extension(x509.SubjectAlternativeName(alt), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .sign(key, hashes.SHA256())
    )
    key_bytes = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                  serialization.NoEncryption())
    fd = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(key_bytes)
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return cert_path, key_path


def server_ssl_context(cert_path: Path, key_path: Path) -> ssl.SSLContext:
    """A TLS server context for the certificate."""
    context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    context.load_cert_chain(str(cert_path), str(key_path))
    return context
