"""HTTPS end to end: a real uvicorn with TLS on 127.0.0.1, a certificate made for the test.

The server's object response reads blocks with ``pread`` under TLS instead of mapping them (TLS
encrypts in user space; see ``cachekit.server.objects.map_block``), and cachekit's remote client
opens ``https://`` locations with Python's default TLS context, which trusts ``SSL_CERT_FILE``.
"""

from __future__ import annotations

import datetime
import ipaddress
import ssl
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import torch
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from cachekit.dataset import CacheDataset
from cachekit.errors import RemoteError
from cachekit.reader import CacheReader
from cachekit.server import ServerConfig

from ._factories import BF16, as_bytes, live_server, random_arrays, write_cache


def self_signed(folder: Path) -> tuple[Path, Path]:
    """A certificate for 127.0.0.1 and its key, as PEM files in ``folder``."""
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "cachekit-test")])
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), critical=False)
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(key, hashes.SHA256())
    )
    cert_file, key_file = folder / "cert.pem", folder / "key.pem"
    cert_file.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_file.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                           serialization.NoEncryption()))
    return cert_file, key_file


@pytest.fixture(scope="module")
def tls_root(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path, dict[str, np.ndarray]]:
    base = tmp_path_factory.mktemp("tls")
    data = random_arrays(np.random.default_rng(11), 100)
    # A hidden-state array large enough for blocks of >= 1 MiB, the size the plain-HTTP path maps.
    data["teacher/hidden"] = np.random.default_rng(12).standard_normal((100, 56, 512)).astype(np.float32).astype(BF16)
    write_cache(base / "root" / "good.zarr", data, shard_rows=64, chunk_rows=16)
    cert, key = self_signed(base)
    return base / "root", cert, key, data


def test_reader_and_dataset_over_https(tls_root: tuple[Path, Path, Path, dict[str, np.ndarray]],
                                       monkeypatch: pytest.MonkeyPatch) -> None:
    root, cert, key, data = tls_root
    monkeypatch.setenv("SSL_CERT_FILE", str(cert))
    config = ServerConfig(root=root, port=0, chunk_bytes=1 << 20)
    with live_server(config, ssl_certfile=str(cert), ssl_keyfile=str(key)) as base:
        assert base.startswith("https://")
        url = f"{base}/v1/caches/good.zarr/objects"
        want = (root / "good.zarr" / "teacher/hidden/c/0/0/0").read_bytes()
        assert len(want) > 2 << 20
        r = httpx.get(f"{url}/teacher/hidden/c/0/0/0", verify=ssl.create_default_context(cafile=str(cert)), timeout=30)
        assert r.status_code == 200 and r.content == want
        got = CacheReader(url).read_indices(list(range(100)))
        for name, arr in data.items():
            assert np.array_equal(as_bytes(got[name]), as_bytes(arr)), name
        rows = CacheDataset(url).fetch(list(range(0, 100, 7)))
        hidden = rows["teacher/hidden"].view(torch.int16).numpy()
        assert np.array_equal(as_bytes(hidden), as_bytes(data["teacher/hidden"][::7])), "teacher/hidden"



def test_untrusted_certificate_is_a_clear_error(tls_root: tuple[Path, Path, Path, dict[str, np.ndarray]],
                                                monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    root, cert, key, _ = tls_root
    other, _ = self_signed(tmp_path)  # trust some other certificate, not the server's
    monkeypatch.setenv("SSL_CERT_FILE", str(other))
    with live_server(ServerConfig(root=root, port=0), ssl_certfile=str(cert), ssl_keyfile=str(key)) as base:
        t0 = time.monotonic()
        with pytest.raises(RemoteError, match="TLS certificate is not trusted .*SSL_CERT_FILE") as err:
            CacheReader(f"{base}/v1/caches/good.zarr/objects", storage_options={"retries": 8, "backoff": 2})
        assert getattr(err.value, "attempts", None) == 1 and time.monotonic() - t0 < 2  # not retried


def test_certificate_for_another_host_is_a_clear_error(tls_root: tuple[Path, Path, Path, dict[str, np.ndarray]],
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """The certificate is trusted but names 127.0.0.1, not "localhost": one line, no retries, and no
    advice about CA bundles (trusting more would not help)."""
    root, cert, key, _ = tls_root
    monkeypatch.setenv("SSL_CERT_FILE", str(cert))
    with live_server(ServerConfig(root=root, port=0), ssl_certfile=str(cert), ssl_keyfile=str(key)) as base:
        url = base.replace("127.0.0.1", "localhost") + "/v1/caches/good.zarr/objects"
        with pytest.raises(RemoteError, match="TLS certificate is not trusted .*[Hh]ostname mismatch") as err:
            CacheReader(url, storage_options={"retries": 8, "backoff": 2})
        assert "SSL_CERT_FILE" not in str(err.value) and getattr(err.value, "attempts", None) == 1

