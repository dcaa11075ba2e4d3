"""``telemetry.zenoh_config``: a Zenoh configuration file under every session, so Zenoh's
TLS and mTLS really hold — tested with certificates made here (openssl, a CA of the test's
own) on 127.0.0.1: a client with the CA and its certificate gets through, one with only the
CA or with nothing is refused, and ``minihumanoid cmd`` reaches a daemon only with them.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import pytest
import zenoh

from minihumanoid.runtime.config import ConfigError, load_config
from minihumanoid.runtime.zenoh_link import (
    ZenohConfigError,
    command_key,
    liveliness_key,
    load_zenoh_config,
    open_session,
)
from tests.helpers import run_cli
from tests.test_config import ROBOT_TOML, ROOT

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not on PATH")


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    """A CA, the daemon's certificate for 127.0.0.1 and an operator's client certificate
    (X.509 v3: rustls refuses v1), and the Zenoh files of each side."""
    d = tmp_path_factory.mktemp("pki")
    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")
    _openssl(
        "req",
        "-x509",
        *ec,
        "-keyout",
        "ca.key",
        "-out",
        "ca.pem",
        "-days",
        "2",
        "-subj",
        "/CN=test CA",
        cwd=d,
    )
    for name, subject, extension in (
        ("daemon", "/CN=127.0.0.1", "subjectAltName=IP:127.0.0.1,DNS:localhost"),
        ("operator", "/CN=operator", "extendedKeyUsage=clientAuth"),
    ):
        (d / f"{name}.ext").write_text(extension + "\n")
        _openssl("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", subject, cwd=d)
        _openssl(
            "x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
            "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext", cwd=d,
        )  # fmt: skip
    tls = {"root_ca_certificate": str(d / "ca.pem")}
    files = {
        "daemon": tls
        | {
            "listen_private_key": str(d / "daemon.key"),
            "listen_certificate": str(d / "daemon.pem"),
            "enable_mtls": True,
        },
        "operator": tls
        | {
            "connect_private_key": str(d / "operator.key"),
            "connect_certificate": str(d / "operator.pem"),
            "enable_mtls": True,  # a client presents its certificate only with this set
        },
        "ca_only": tls,
    }
    for name, settings in files.items():
        (d / f"{name}.json5").write_text(json.dumps({"transport": {"link": {"tls": settings}}}))
    return d


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_mtls_lets_only_the_certified_client_in(pki: Path) -> None:
    endpoint = f"tls/127.0.0.1:{_free_port()}"
    daemon = open_session([endpoint], (), pki / "daemon.json5")
    got: list[bytes] = []
    daemon.declare_subscriber("mh/**", lambda sample: got.append(sample.payload.to_bytes()))
    try:
        for name in ("operator", "ca_only", None):
            client = open_session((), [endpoint], pki / f"{name}.json5" if name else None)
            try:
                # the certified client until it is in (a slow machine's handshake may take
                # seconds); the others for 3 s, which must not get them in
                deadline = time.monotonic() + (30.0 if name == "operator" else 3.0)
                while time.monotonic() < deadline and not (name == "operator" and got):
                    client.put("mh/x", str(name).encode())
                    time.sleep(0.1)
            finally:
                client.close()
    finally:
        daemon.close()
    assert set(got) == {b"operator"}  # the others never connected


def test_cmd_reaches_a_tls_daemon_only_with_the_certificates(pki: Path) -> None:
    endpoint = f"tls/127.0.0.1:{_free_port()}"
    daemon = open_session([endpoint], (), pki / "daemon.json5")  # stands in for the daemon
    token = daemon.liveliness().declare_token(liveliness_key("minihumanoid", "robot"))
    got: list[bytes] = []
    daemon.declare_subscriber(
        command_key("minihumanoid", "robot", "mode"), lambda s: got.append(s.payload.to_bytes())
    )
    try:
        base = ("cmd", "--connect", endpoint, "--timeout", "3")
        refused = run_cli(*base, "mode", "stop")
        assert refused.returncode == 1 and "no daemon" in refused.stderr and not got
        certified = run_cli(  # (longer: the TLS handshake and the token's spread on a slow machine)
            "cmd", "--connect", endpoint, "--timeout", "8", "--zenoh-config", str(pki / "operator.json5"),
            "mode", "stop",
        )  # fmt: skip
        # it reached the daemon and sent; this stand-in never answers
        assert certified.returncode == 1 and "answer" in certified.stderr, certified.stderr
        assert got and json.loads(got[0]) == {"mode": "stop"}
    finally:
        token.undeclare()
        daemon.close()


def test_the_config_names_the_zenoh_file_and_checks_it(pki: Path, tmp_path: Path) -> None:
    tls_listen = ROBOT_TOML.replace('listen = ["tcp/127.0.0.1:7447"]', 'listen = ["tls/127.0.0.1:7447"]', 1)
    path = tmp_path / "robot.toml"
    path.write_text(tls_listen)
    with pytest.raises(ConfigError, match=r"telemetry.zenoh_config: missing; tls/127.0.0.1:7447 needs"):
        load_config(path)
    path.write_text(
        tls_listen.replace("[telemetry]", f'[telemetry]\nzenoh_config = "{pki / "daemon.json5"}"', 1)
    )
    assert load_config(path)["telemetry"]["zenoh_config"] == str(pki / "daemon.json5")
    broken = tmp_path / "broken.json5"
    broken.write_text("{ transport: { link: { tls: { enable_mtls: 'yes please' } } } }")
    path.write_text(tls_listen.replace("[telemetry]", f'[telemetry]\nzenoh_config = "{broken}"', 1))
    with pytest.raises(ConfigError, match=r"telemetry.zenoh_config: .*broken.json5: Zenoh refuses it"):
        load_config(path)
    with pytest.raises(ZenohConfigError, match="no such file"):
        load_zenoh_config(tmp_path / "absent.json5")
    assert isinstance(load_zenoh_config(pki / "daemon.json5"), zenoh.Config)
    # the CLI: one line, exit 2
    result = run_cli("check-config", str(path))
    assert result.returncode == 2 and result.stderr.count("\n") == 1 and "Zenoh refuses it" in result.stderr
    result = run_cli("cmd", "--zenoh-config", str(tmp_path / "absent.json5"), "mode", "stop")
    assert result.returncode == 2 and "--zenoh-config" in result.stderr and result.stderr.count("\n") == 1
    assert (ROOT / "configs" / "robot.toml").is_file()
