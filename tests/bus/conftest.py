"""Fixtures of the bus tests: loopback endpoints, labs with their own key space, sessions that
are always closed, bounded waits, and TLS certificates generated per test session."""

from __future__ import annotations

import datetime
import ipaddress
import socket
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from nsblab.bus import Bus
from nsblab.config import Lab, load_config


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def endpoint() -> Callable[..., str]:
    """``endpoint()`` → ``tcp/127.0.0.1:<a port free right now>`` (``proto``/``host`` optional)."""

    def make(proto: str = "tcp", host: str = "127.0.0.1") -> str:
        return f"{proto}/{host}:{_free_port()}"

    return make


def _wait_for(condition: Callable[[], Any], timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return bool(condition())
        time.sleep(0.005)
    return True


@pytest.fixture
def wait_for() -> Callable[..., bool]:
    """``wait_for(condition, timeout=5)``: poll until true or the timeout; the last truth value."""
    return _wait_for


@pytest.fixture
def make_lab() -> Callable[..., Lab]:
    """The paper lab under a fresh lab name (its own key space), with a zenoh section."""
    name = f"t{uuid.uuid4().hex[:10]}"

    def make(**zenoh: Any) -> Lab:
        return load_config("paper", overrides={"lab": name, "zenoh": zenoh})

    return make


@pytest.fixture
def closing() -> Iterator[Callable[[Any], Any]]:
    """Register a Bus or zenoh.Session to be closed at teardown (newest first)."""
    opened: list[Any] = []

    def register(thing: Any) -> Any:
        opened.append(thing)
        return thing

    yield register
    for thing in reversed(opened):
        thing.close()


@pytest.fixture
def open_bus(closing: Callable[[Any], Any]) -> Callable[..., Bus]:
    def make(lab: Lab, node: str, **overrides: Any) -> Bus:
        return closing(Bus(lab, node, **overrides))

    return make


# --- TLS material -----------------------------------------------------------------------------


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    path.write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
    )


def make_pki(folder: Path, prefix: str) -> dict[str, str]:
    """A CA and, signed by it, a server certificate for localhost/127.0.0.1 and a client one."""
    now = datetime.datetime.now(datetime.timezone.utc)
    valid = {"not_valid_before": now - datetime.timedelta(hours=1)}
    valid["not_valid_after"] = now + datetime.timedelta(days=1)
    ca_key = _key()
    ca = (
        x509.CertificateBuilder(**valid)
        .subject_name(_name(f"{prefix} test CA"))
        .issuer_name(_name(f"{prefix} test CA"))
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    files = {"ca": folder / f"{prefix}-ca.pem"}
    files["ca"].write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    san = x509.SubjectAlternativeName(
        [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
    )
    for role, usage in (
        ("server", ExtendedKeyUsageOID.SERVER_AUTH),
        ("client", ExtendedKeyUsageOID.CLIENT_AUTH),
    ):
        key = _key()
        cert = (
            x509.CertificateBuilder(**valid)
            .subject_name(_name(f"{prefix}-{role}"))
            .issuer_name(ca.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .add_extension(san, critical=False)
            .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .sign(ca_key, hashes.SHA256())
        )
        files[role] = folder / f"{prefix}-{role}.pem"
        files[role].write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        files[f"{role}_key"] = folder / f"{prefix}-{role}.key"
        _write_key(files[f"{role}_key"], key)
    return {name: str(path) for name, path in files.items()}


@pytest.fixture(scope="session")
def pki(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, str]]:
    """The lab's PKI and an unrelated one (a client trusting the wrong CA)."""
    folder = tmp_path_factory.mktemp("pki")
    return {"lab": make_pki(folder, "lab"), "other": make_pki(folder, "other")}
