"""comms.zenoh_transport: two real Zenoh sessions on loopback, explicit endpoints only."""

from __future__ import annotations

import asyncio
import threading

import pytest

from comms.transport import FleetKeys, Reply
from comms.zenoh_transport import ZenohSettings, ZenohTransport, endpoints
from helpers import connected, free_port
from planning.errors import SightlinkError


async def pair():
    port = free_port()
    server = ZenohTransport(ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",)))
    client = ZenohTransport(ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",)))
    await server.open()
    await client.open()
    await connected(server, client)
    return server, client


def test_publish_subscribe_request_reply():
    keys = FleetKeys("t1")

    async def run():
        server, client = await pair()
        loop_thread = threading.get_ident()
        got: list[tuple[str, bytes, bool]] = []
        sub = server.subscribe(keys.state("*"), lambda k, d: got.append((k, d, threading.get_ident() == loop_thread)))

        async def handler(key: str, payload: bytes) -> Reply | None:
            if payload == b"silent":
                return None
            if payload == b"bad":
                return Reply(b"no", ok=False)
            await asyncio.sleep(0.01)  # a handler may await before answering
            return Reply(payload[::-1])

        server.serve(keys.order(3), handler)
        await asyncio.sleep(0.3)  # declarations propagate
        await client.publish(keys.state(3), b"\x01\x02")
        await client.publish(keys.beacon(1), b"not a state")
        answers = await client.request(keys.order(3), b"abc", timeout=2.0)
        errors = await client.request(keys.order(3), b"bad", timeout=2.0)
        silent = await client.request(keys.order(3), b"silent", timeout=2.0)
        nobody = await client.request(keys.order(4), b"abc", timeout=0.5)
        for _ in range(40):
            if got:
                break
            await asyncio.sleep(0.05)
        sub.close()
        await client.close()
        assert not client.connected()
        await server.close()
        return got, answers, errors, silent, nobody

    got, answers, errors, silent, nobody = asyncio.run(run())
    assert got == [("sightlink/@v1/t1/vehicle/3/state", b"\x01\x02", True)]
    assert answers == [Reply(b"cba", True)]
    assert errors == [Reply(b"no", False)]
    assert silent == [] and nobody == []


def test_settings_are_validated():
    with pytest.raises(SightlinkError, match="endpoint"):
        ZenohSettings(listen=("127.0.0.1:7447",))
    with pytest.raises(SightlinkError, match="at least one"):
        ZenohSettings()
    with pytest.raises(SightlinkError, match="cannot listen"):
        ZenohSettings(listen=("tcp/127.0.0.1:1",), mode="client")
    assert endpoints("127.0.0.1:1, udp/127.0.0.1:2") == ("tcp/127.0.0.1:1", "udp/127.0.0.1:2")
    with pytest.raises(SightlinkError, match="fleet name"):
        FleetKeys("a/b")
    # every key lives under the verbatim version chunk
    k = FleetKeys("f")
    assert {k.state(1), k.order(1), k.progress(1), k.beacon(2)} == {
        "sightlink/@v1/f/vehicle/1/state", "sightlink/@v1/f/vehicle/1/order",
        "sightlink/@v1/f/vehicle/1/progress", "sightlink/@v1/f/unit/2/beacon"}


def test_link_loss_is_reported_and_the_session_reconnects():
    async def run():
        port = free_port()
        listen = ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",))
        # the connecting side starts first: nothing listens yet, which must not fail
        client = ZenohTransport(ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",)))
        await client.open()
        seen = [client.connected()]

        async def until(value: bool) -> bool:
            for _ in range(200):
                if client.connected() == value:
                    return True
                await asyncio.sleep(0.05)
            return False

        server = ZenohTransport(listen)
        await server.open()
        seen.append(await until(True))
        await server.close()
        seen.append(await until(False))
        server = ZenohTransport(listen)
        await server.open()
        seen.append(await until(True))
        await server.close()
        await client.close()
        return seen

    assert asyncio.run(run()) == [False, True, True, True]


# ------------------------------------------------------------------ TLS with mutual authentication


def _certificates(tmp, names=("rover", "gs"), ca_name="fleet CA"):
    """A CA and one certificate per name (SAN 127.0.0.1 and localhost), PEM files in `tmp`."""
    import datetime
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.timezone.utc)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name_x = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, ca_name)])
    ca = (x509.CertificateBuilder().subject_name(ca_name_x).issuer_name(ca_name_x).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(hours=1))
          .not_valid_after(now + datetime.timedelta(days=1))
          .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
          .sign(ca_key, hashes.SHA256()))
    ca_path = tmp / f"{ca_name.replace(' ', '_')}.pem"
    ca_path.write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    out = {"ca": str(ca_path)}
    for name in names:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
                .issuer_name(ca_name_x).public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(now - datetime.timedelta(hours=1)).not_valid_after(now + datetime.timedelta(days=1))
                .add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost"),
                                                            x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
                               critical=False)
                .sign(ca_key, hashes.SHA256()))
        (tmp / f"{name}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        kp = tmp / f"{name}.key"
        kp.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                         serialization.NoEncryption()))
        kp.chmod(0o600)
        out[name] = (str(tmp / f"{name}.pem"), str(kp))
    return out


@pytest.mark.slow
def test_tls_with_mutual_authentication(tmp_path):
    pytest.importorskip("cryptography")
    from comms.zenoh_transport import TlsSettings

    certs = _certificates(tmp_path)
    other = _certificates(tmp_path, names=("intruder",), ca_name="other CA")
    port = free_port()
    keys = FleetKeys("tls")

    async def reachable(settings) -> bool:
        client = ZenohTransport(settings)
        await client.open()
        try:
            for _ in range(40):
                if client.connected():
                    replies = await client.request(keys.order(1), b"ping", timeout=1.0)
                    return [r.payload for r in replies] == [b"pong"]
                await asyncio.sleep(0.05)
            return False
        finally:
            await client.close()

    async def run():
        server = ZenohTransport(ZenohSettings(listen=(f"tls/127.0.0.1:{port}",),
                                              tls=TlsSettings(certs["ca"], *certs["rover"])))
        await server.open()

        async def pong(key, payload):
            return Reply(b"pong")

        server.serve(keys.order(1), pong)
        try:
            endpoint = (f"tls/127.0.0.1:{port}",)
            good = await reachable(ZenohSettings(connect=endpoint, tls=TlsSettings(certs["ca"], *certs["gs"])))
            # a certificate from another CA, and a client without any certificate, are refused
            foreign = await reachable(ZenohSettings(connect=endpoint,
                                                    tls=TlsSettings(certs["ca"], *other["intruder"])))
            plain = await reachable(ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",)))
            return good, foreign, plain
        finally:
            await server.close()

    good, foreign, plain = asyncio.run(run())
    assert good and not foreign and not plain


def test_tls_settings_are_checked(tmp_path):
    pytest.importorskip("cryptography")
    import os

    from comms.zenoh_transport import TlsSettings

    certs = _certificates(tmp_path, names=("rover",))
    with pytest.raises(SightlinkError, match="must be tls/"):
        ZenohSettings(listen=("tcp/127.0.0.1:7447",), tls=TlsSettings(certs["ca"], *certs["rover"]))
    with pytest.raises(SightlinkError, match="no such file"):
        TlsSettings(str(tmp_path / "missing.pem"), *certs["rover"])
    os.chmod(certs["rover"][1], 0o644)
    with pytest.raises(SightlinkError, match="readable by group or others"):
        TlsSettings(certs["ca"], *certs["rover"])
