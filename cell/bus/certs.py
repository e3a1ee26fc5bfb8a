"""The cell's own certificate authority: one CA, one certificate and key per role.

Mutual TLS on the bus needs every peer to prove who it is. The cell makes its own CA
(`DIR/ca.pem`, its key `DIR/ca.key` kept beside it to sign more later) and signs one
certificate per role (`DIR/ROLE.pem`, `DIR/ROLE.key`) whose common name is the role:
Zenoh's access control matches a remote peer by that name (`cell.bus.security`). A
peer accepts only certificates signed by this CA, so the CA key is the cell's secret:
keep it off the hosts that do not make certificates.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

ROLES = ("sim", "perception", "control", "monitor", "dashboard", "camera")
CA_NAME = "monopick cell CA"
DAYS = 825  # the longest a leaf certificate is commonly trusted for


class CertError(RuntimeError):
    """A certificate folder that cannot be used: says which file and why."""


@dataclass(frozen=True)
class CertInfo:
    """What `cell certs --show` prints of one certificate."""

    file: str
    role: str  # its common name
    issuer: str
    not_after: dt.datetime
    signed_by_ca: bool

    @property
    def expired(self) -> bool:
        """Past its end of validity."""
        return self.not_after <= dt.datetime.now(dt.UTC)


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "monopick"),
                      x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    path.write_bytes(key.private_bytes(serialization.Encoding.PEM,
                                       serialization.PrivateFormat.PKCS8,
                                       serialization.NoEncryption()))
    path.chmod(0o600)


def make_certs(folder: Path, roles: tuple[str, ...] = ROLES, days: int = DAYS,
               hosts: tuple[str, ...] = ("127.0.0.1", "localhost")) -> list[Path]:
    """A new CA and one certificate per role in `folder`; returns the files written.

    Each certificate serves both ends of a link (a peer listens and connects), names
    `hosts` (IP addresses or DNS names) as where it may be reached, and is valid for
    `days` from now. An existing CA in the folder is reused, so that a role added later
    joins the same cell.
    """
    folder.mkdir(parents=True, exist_ok=True)
    now = dt.datetime.now(dt.UTC)
    ca_pem, ca_key_path = folder / "ca.pem", folder / "ca.key"
    written: list[Path] = []
    if ca_pem.exists() and ca_key_path.exists():
        ca_cert = x509.load_pem_x509_certificate(ca_pem.read_bytes())
        loaded = serialization.load_pem_private_key(ca_key_path.read_bytes(), None)
        if not isinstance(loaded, ec.EllipticCurvePrivateKey):
            raise CertError(f"{ca_key_path}: not an EC private key")
        ca_key = loaded
    else:
        ca_key = ec.generate_private_key(ec.SECP256R1())
        ca_cert = (
            x509.CertificateBuilder().subject_name(_name(CA_NAME)).issuer_name(_name(CA_NAME))
            .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=max(days, 1) * 2))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(False, False, False, False, False, True, True, False,
                                         False), critical=True)
            .sign(ca_key, hashes.SHA256())
        )
        ca_pem.write_bytes(ca_cert.public_bytes(serialization.Encoding.PEM))
        _write_key(ca_key_path, ca_key)
        written += [ca_pem, ca_key_path]
    alt: list[x509.GeneralName] = []
    for h in hosts:
        try:
            alt.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            alt.append(x509.DNSName(h))
    for role in roles:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder().subject_name(_name(role)).issuer_name(ca_cert.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                  ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.SubjectAlternativeName(alt), critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        pem, key_path = folder / f"{role}.pem", folder / f"{role}.key"
        pem.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        _write_key(key_path, key)
        written += [pem, key_path]
    return written


def show_certs(folder: Path) -> list[CertInfo]:
    """Every certificate of a folder (the CA first): its role, issuer and expiry."""
    ca_pem = folder / "ca.pem"
    if not ca_pem.is_file():
        raise CertError(f"{ca_pem}: no CA certificate (make one with `cell certs {folder}`)")
    ca = x509.load_pem_x509_certificate(ca_pem.read_bytes())
    return [_info(pem, ca) for pem in
            [ca_pem, *sorted(p for p in folder.glob("*.pem") if p.name != "ca.pem")]]


def _info(pem: Path, ca: x509.Certificate) -> CertInfo:
    """One certificate's role, issuer and expiry, and whether `ca` signed it."""
    try:
        cert = x509.load_pem_x509_certificate(pem.read_bytes())
    except ValueError as exc:
        raise CertError(f"{pem}: not a PEM certificate ({exc})") from exc
    try:
        cert.verify_directly_issued_by(ca)
        signed = True
    except (ValueError, TypeError, InvalidSignature):
        signed = False
    cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    issuer = cert.issuer.get_attributes_for_oid(NameOID.COMMON_NAME)
    return CertInfo(pem.name, str(cn[0].value) if cn else "?",
                    str(issuer[0].value) if issuer else "?", cert.not_valid_after_utc, signed)


def role_files(folder: Path, role: str) -> tuple[Path, Path, Path]:
    """The CA certificate, and the role's certificate and key, checked to exist."""
    files = (folder / "ca.pem", folder / f"{role}.pem", folder / f"{role}.key")
    for f in files:
        if not f.is_file():
            raise CertError(f"bus.tls_dir: {f} is missing (make the folder with "
                            f"`cell certs {folder}`)")
    return files


def check_role(folder: Path, role: str) -> None:
    """A peer's own certificate is there, of the folder's CA, for its role, and in date."""
    ca_pem, pem, _ = role_files(folder, role)
    try:
        ca = x509.load_pem_x509_certificate(ca_pem.read_bytes())
    except ValueError as exc:
        raise CertError(f"{ca_pem}: not a PEM certificate ({exc})") from exc
    mine = _info(pem, ca)
    if not mine.signed_by_ca:
        raise CertError(f"{pem}: not signed by {folder / 'ca.pem'}")
    if mine.role != role:
        raise CertError(f"{pem}: its common name is {mine.role!r}, not the role {role!r}")
    if mine.expired:
        raise CertError(f"{pem}: expired on {mine.not_after:%Y-%m-%d}")


def check_peer(endpoint: str, folder: Path, role: str, timeout: float = 3.0) -> str | None:
    """Shake hands with the TLS peer at `endpoint` as `role`; why it is refused, or None.

    Zenoh refuses a peer whose certificate is expired or of another CA without saying
    which peer or why, and keeps trying. This one handshake, before the session opens,
    names both: the endpoint and the common name the peer shows, and the reason (expired
    on what day, signed by another CA and which, not naming the address it was reached
    at), or that the peer refused this side's certificate. None: the peer is accepted,
    or nobody listens there yet (Zenoh keeps trying, as without TLS).
    """
    import socket
    import ssl

    proto, _, address = endpoint.partition("/")
    host, _, port = address.split("#", 1)[0].rpartition(":")
    if proto != "tls" or not port.isdigit():
        return None
    ca_pem, pem, key = role_files(folder, role)
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    ctx.load_verify_locations(str(ca_pem))
    ctx.load_cert_chain(str(pem), str(key))
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout) as raw, \
                ctx.wrap_socket(raw, server_hostname=host.strip("[]")):
            return None
    except ssl.SSLCertVerificationError as exc:
        return _refusal(endpoint, host.strip("[]"), int(port), timeout, ca_pem, exc)
    except ssl.SSLError as exc:
        return f"the peer at {endpoint} refused the {role} certificate ({exc.reason})"
    except OSError:
        return None


def _refusal(endpoint: str, host: str, port: int, timeout: float, ca_pem: Path,
             exc: Exception) -> str:
    """Why the certificate the peer at `endpoint` shows is refused, naming the peer."""
    import socket
    import ssl

    look = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    look.check_hostname, look.verify_mode = False, ssl.CERT_NONE
    try:  # look at what it shows, trusting nothing
        with socket.create_connection((host, port), timeout=timeout) as raw, \
                look.wrap_socket(raw, server_hostname=host) as tls:
            der = tls.getpeercert(binary_form=True)
    except (OSError, ssl.SSLError):
        der = None
    if der is None:
        return f"refused the peer at {endpoint}: {exc}"
    cert = x509.load_der_x509_certificate(der)
    ca = x509.load_pem_x509_certificate(ca_pem.read_bytes())
    cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    who = f"the peer at {endpoint} ({_text(cn[0].value) if cn else 'no common name'})"
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        issuer = cert.issuer.get_attributes_for_oid(NameOID.COMMON_NAME)
        return (f"refused {who}: its certificate is not signed by {ca_pem} (issuer "
                f"{_text(issuer[0].value) if issuer else '?'})")
    if cert.not_valid_after_utc <= dt.datetime.now(dt.UTC):
        return f"refused {who}: its certificate expired on {cert.not_valid_after_utc:%Y-%m-%d}"
    return f"refused {who}: {getattr(exc, 'verify_message', exc)}"


def _text(value: str | bytes) -> str:
    return value.decode(errors="replace") if isinstance(value, bytes) else value
