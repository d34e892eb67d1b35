"""``aerotwin certs DIR``: a certificate authority and one key + certificate per bus identity, for zenoh's
mutual TLS (``tls/`` links with ``enable_mtls``) and its access control by certificate common name.

Definitions (what the files are, exactly):

- ``DIR/ca.pem`` / ``DIR/ca.key``: a self-signed CA certificate (``CN=aerotwin CA``, basicConstraints
  CA:TRUE, pathlen 0, keyCertSign) and its key. ``ca.key`` stays on the machine that issues certificates; a
  drone needs only ``ca.pem``.
- ``DIR/{identity}.pem`` / ``DIR/{identity}.key``: a leaf certificate whose subject common name *is* the
  identity (the router's access control matches it: :mod:`aerotwin.common.acl`), signed by the CA, with
  extended key usage serverAuth + clientAuth. The ``router`` certificate's subjectAltName holds
  ``localhost``, ``127.0.0.1`` and every ``--san`` (the names clients verify it by); the others hold their own
  name only. Keys are ECDSA P-256 in PKCS#8 PEM, written with mode 0600.

Running it again on the same DIR keeps the CA and every certificate already there (``--force`` reissues the
leaves), so ``aerotwin certs DIR --drones d7`` admits one more drone without touching the others.

:func:`check_identity` is what every service runs at start when it is given ``--certs``: the files exist,
the key is private (no group/other permission bits), the certificate is within its validity period, is
signed by ``ca.pem``, names the identity, and matches the key. Any failure is one :class:`CertError` line.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import logging
import os
import stat
import sys
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)

SERVICE_IDENTITIES = ("router", "processor", "trainer", "recon", "viewer", "foxglove", "field", "observer")
"""Every identity but the drones'; ``drone-{d}`` is added per drone."""
DRONE_PREFIX = "drone-"
DEFAULT_DRONES = ("d0", "d1")
"""The drones of ``aerotwin up``'s default ``--drones 2``."""
DEFAULT_DAYS = 365
"""Leaf validity: a year, renewed by running ``aerotwin certs DIR --force``; the CA lasts ten."""
CA_DAYS = 3650
ROUTER_NAMES = ("localhost", "127.0.0.1")


class CertError(ValueError):
    """A certificate setup that cannot be used; the message is one line saying which file and why."""


def drone_identity(drone: str) -> str:
    return f"{DRONE_PREFIX}{drone}"


def identities(drones: list[str] | tuple[str, ...] = DEFAULT_DRONES) -> list[str]:
    return [*SERVICE_IDENTITIES, *(drone_identity(d) for d in drones)]


@dataclass(frozen=True)
class Paths:
    """The three files of one identity in a certificate folder."""

    ca: Path
    cert: Path
    key: Path

    @classmethod
    def of(cls, certs_dir: str | os.PathLike, identity: str) -> "Paths":
        d = Path(certs_dir)
        return cls(d / "ca.pem", d / f"{identity}.pem", d / f"{identity}.key")


# ---------------------------------------------------------------------------------------------- issuing
def _now() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


def _write(path: Path, data: bytes, private: bool) -> None:
    """Write atomically; a key is created 0600 from the start (never readable by others, even briefly)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.unlink(missing_ok=True)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def _new_key():
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _key_pem(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _cert_pem(cert) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return cert.public_bytes(serialization.Encoding.PEM)


def _san(name: str):
    from cryptography import x509

    try:
        return x509.IPAddress(ipaddress.ip_address(name))
    except ValueError:
        return x509.DNSName(name)


def make_ca(days: int = CA_DAYS, not_before: dt.datetime | None = None):
    """A new CA: (key, certificate)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import NameOID

    key = _new_key()
    name = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "aerotwin"),
                      x509.NameAttribute(NameOID.COMMON_NAME, "aerotwin CA")])
    start = not_before or _now() - dt.timedelta(minutes=5)
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(start)
            .not_valid_after(start + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(ski, critical=False)
            .sign(key, hashes.SHA256()))
    return key, cert


def make_leaf(identity: str, ca_key, ca_cert, sans: list[str] | tuple[str, ...] = (), days: int = DEFAULT_DAYS,
              not_before: dt.datetime | None = None):
    """A new leaf for ``identity`` signed by the CA: (key, certificate). ``sans`` default to the identity."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    key = _new_key()
    start = not_before or _now() - dt.timedelta(minutes=5)
    names = list(dict.fromkeys(sans or [identity]))
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "aerotwin"),
                                     x509.NameAttribute(NameOID.COMMON_NAME, identity)]))
            .issuer_name(ca_cert.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(start)
            .not_valid_after(start + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=True, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.SubjectAlternativeName([_san(n) for n in names]), critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
    return key, cert


def write_leaf(certs_dir: str | os.PathLike, identity: str, key, cert) -> Paths:
    p = Paths.of(certs_dir, identity)
    _write(p.key, _key_pem(key), private=True)
    _write(p.cert, _cert_pem(cert), private=False)
    return p


def _load_ca(d: Path):
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    ca_key = serialization.load_pem_private_key((d / "ca.key").read_bytes(), password=None)
    ca_cert = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    return ca_key, ca_cert


def ensure(certs_dir: str | os.PathLike, drones: list[str] | tuple[str, ...] = DEFAULT_DRONES,
           sans: list[str] | tuple[str, ...] = (), days: int = DEFAULT_DAYS, force: bool = False) -> list[str]:
    """Make ``certs_dir`` hold the CA and every identity's key and certificate; return the identities issued
    now (those already there are kept unless ``force``). A folder with certificates but no ``ca.key`` cannot
    issue more: that is a :class:`CertError`."""
    d = Path(certs_dir)
    d.mkdir(parents=True, exist_ok=True)
    todo = [ident for ident in identities(list(drones))
            if force or not (Paths.of(d, ident).cert.exists() and Paths.of(d, ident).key.exists())
            or (ident == "router" and _lacks_sans(Paths.of(d, ident).cert, list(sans)))]
    if not todo:
        return []
    if (d / "ca.pem").exists() and not (d / "ca.key").exists():
        raise CertError(f"{d} has ca.pem but no ca.key: it cannot issue {', '.join(todo)} (run aerotwin certs where "
                        f"the CA key is)")
    if (d / "ca.pem").exists():
        ca_key, ca_cert = _load_ca(d)
    else:
        ca_key, ca_cert = make_ca()
        _write(d / "ca.key", _key_pem(ca_key), private=True)
        _write(d / "ca.pem", _cert_pem(ca_cert), private=False)
        log.info("new CA %s", d / "ca.pem")
    issued = []
    for ident in todo:
        extra = list(sans) if ident == "router" else []
        names = [*ROUTER_NAMES, *extra] if ident == "router" else [ident]
        key, cert = make_leaf(ident, ca_key, ca_cert, names, days)
        write_leaf(d, ident, key, cert)
        issued.append(ident)
    return issued


def _lacks_sans(cert_path: Path, sans: list[str]) -> bool:
    """True when an existing router certificate does not cover every requested ``--san`` (it is reissued)."""
    if not sans:
        return False
    from cryptography import x509

    cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
    have = {str(v) for v in cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
            .get_values_for_type(x509.DNSName)}
    have |= {str(v) for v in cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
             .get_values_for_type(x509.IPAddress)}
    return any(str(_san(s).value) not in have for s in sans)


def drones_in(certs_dir: str | os.PathLike) -> list[str]:
    """The drones that have a certificate in ``certs_dir`` (``drone-{d}.pem``), sorted."""
    return sorted(p.stem[len(DRONE_PREFIX):] for p in Path(certs_dir).glob(f"{DRONE_PREFIX}*.pem"))


# ---------------------------------------------------------------------------------------------- checking
def check_identity(certs_dir: str | os.PathLike, identity: str, now: dt.datetime | None = None) -> Paths:
    """Every check a service makes before it opens a TLS session as ``identity``; raises :class:`CertError`."""
    from cryptography import x509
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives import serialization
    from cryptography.x509.oid import NameOID

    p = Paths.of(certs_dir, identity)
    for what, path in (("CA certificate", p.ca), ("certificate", p.cert), ("private key", p.key)):
        if not path.is_file():
            raise CertError(f"missing {what} {path} for identity {identity!r} (make one: aerotwin certs {certs_dir})")
    mode = stat.S_IMODE(p.key.stat().st_mode)
    if mode & 0o077:
        raise CertError(f"private key {p.key} has open permissions {mode:04o}; it must be readable by its owner "
                        f"only (chmod 600 {p.key})")
    try:
        ca = x509.load_pem_x509_certificate(p.ca.read_bytes())
    except ValueError as e:
        raise CertError(f"{p.ca} is not a PEM certificate ({e})") from None
    try:
        cert = x509.load_pem_x509_certificate(p.cert.read_bytes())
    except ValueError as e:
        raise CertError(f"{p.cert} is not a PEM certificate ({e})") from None
    try:
        key = serialization.load_pem_private_key(p.key.read_bytes(), password=None)
    except (ValueError, TypeError) as e:
        raise CertError(f"{p.key} is not an unencrypted PEM private key ({e})") from None
    now = now or _now()
    for name, c in (("CA certificate " + str(p.ca), ca), ("certificate " + str(p.cert), cert)):
        if now < c.not_valid_before_utc:
            raise CertError(f"{name} is not valid before {c.not_valid_before_utc:%Y-%m-%d %H:%M} UTC")
        if now > c.not_valid_after_utc:
            raise CertError(f"{name} expired on {c.not_valid_after_utc:%Y-%m-%d %H:%M} UTC "
                            f"(renew: aerotwin certs {certs_dir} --force)")
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        raise CertError(f"certificate {p.cert} is not signed by the CA {p.ca}") from None
    cns = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
    if cns != [identity]:
        raise CertError(f"certificate {p.cert} is for {cns or 'no common name'}, not identity {identity!r}")
    pub = serialization.PublicFormat.SubjectPublicKeyInfo
    if (key.public_key().public_bytes(serialization.Encoding.DER, pub)
            != cert.public_key().public_bytes(serialization.Encoding.DER, pub)):
        raise CertError(f"private key {p.key} does not belong to certificate {p.cert}")
    return p


def check_endpoints(certs_dir: str | os.PathLike, endpoints) -> None:
    """A secure session's endpoints are all ``tls/``; any other is a :class:`CertError`, never a plain link."""
    plain = [str(e) for e in endpoints if not str(e).startswith("tls/")]
    if plain:
        raise CertError(f"secure bus (--certs {certs_dir}): endpoint {plain[0]} is not tls/; refusing a plain link "
                        f"(use tls/{plain[0].split('/', 1)[-1]})")


# ---------------------------------------------------------------------------------------------- CLI
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="aerotwin certs", description="A CA and one key + certificate per identity of "
                                "the secure bus (README, \"Secure bus\").",
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("dir", help="folder for ca.pem, ca.key and {identity}.pem/.key")
    p.add_argument("--drones", default=",".join(DEFAULT_DRONES),
                   help="comma-separated drone names: one drone-{d} identity each")
    p.add_argument("--san", action="append", default=[],
                   help="another host name or IP address the router is reached by (repeatable)")
    p.add_argument("--days", type=int, default=DEFAULT_DAYS, help="validity of the leaf certificates")
    p.add_argument("--force", action="store_true", help="reissue every leaf certificate (the CA is kept)")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    drones = [d.strip() for d in a.drones.split(",") if d.strip()]
    from aerotwin.bus_schema import keys

    try:
        for d in drones:
            keys.drone_all("x", d)  # a drone name is one key chunk
        issued = ensure(a.dir, drones, a.san, a.days, a.force)
    except (CertError, keys.KeyError_, OSError) as e:
        print(f"aerotwin certs: error: {e}", file=sys.stderr)
        return 2
    kept = [i for i in identities(drones) if i not in issued]
    print(f"{a.dir}: issued {', '.join(issued) or 'nothing'}; kept {', '.join(kept) or 'nothing'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
