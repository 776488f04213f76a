"""``wolfpack certs``: a private CA, one certificate per identity of a run, and the matching
Zenoh configs (mutual TLS, access control by certificate common name).

Identities (the certificate's common name is the identity): ``router`` (the site's router),
``world``, ``agent-<id>``, ``approximator`` and ``viewer``; what each may do is derived from
the key table (:mod:`bus.acl`, from :data:`bus.keys.ROUTES`).  Two topologies:

* ``client`` (the default of ``wolfpack certs``): every process but the router is a Zenoh
  *client* of the router, which is the only listener and applies the rules of
  :func:`access_rules` to every message crossing each link, so no process reaches another
  except through it (two TLS hops and the router's checks per message).
* ``peer`` (``wolfpack certs --peer``, and ``wolfpack up --secure``): every process is a Zenoh
  *peer* listening with mutual TLS on its own endpoint; it connects to the router (discovery,
  and the relay for clients such as a late viewer) and, once the router has told it where the
  others listen, links to them directly.  Each peer's config carries the rules of
  :func:`bus.acl.peer_access_rules`: deny by default, every other identity's grants on the
  links to it, the router's as a relay.  The router keeps the rules of every identity.

The configs carry their certificate, key and the CA inline (base64), so one file is all a
host needs; they are written mode 0600.  ``ca.key`` signs new certificates and belongs on no
robot.
"""

from __future__ import annotations

import base64
import datetime as dt
import ipaddress
import json
import os
from collections.abc import Iterable, Sequence
from pathlib import Path

from bus import acl
from bus.acl import access_rules, peer_access_rules
from bus.keys import check_run


def identity_names(agents: Iterable[int]) -> list[str]:
    """Every identity a run's certificates are made for: the router and the run's processes."""
    return ["router", *acl.identity_names(agents)]


# -- certificates ----------------------------------------------------------------------------
def _key():
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _pem_key(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )


def _pem_cert(cert) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return cert.public_bytes(serialization.Encoding.PEM)


def _name(cn: str, run: str):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, f"wolfpack run {run}"),
            x509.NameAttribute(NameOID.COMMON_NAME, cn),
        ]
    )


def _san(host: str):
    from cryptography import x509

    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def make_ca(run: str, days: int):
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes

    key = _key()
    now = dt.datetime.now(dt.UTC)
    name = _name(f"wolfpack CA {run}", run)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def issue(ca_key, ca_cert, cn: str, run: str, hosts: Sequence[str], days: int):
    """A leaf certificate for identity ``cn``, valid as TLS server (for ``hosts``) and client."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID

    key = _key()
    now = dt.datetime.now(dt.UTC)
    sans = [x509.DNSName(cn), *(_san(h) for h in hosts)]
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(cn, run))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.SubjectAlternativeName(sans), critical=False)
        .add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), False
        )
        .sign(ca_key, hashes.SHA256())
    )
    return key, cert


# -- Zenoh configs ---------------------------------------------------------------------------
def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def zenoh_config(
    identity: str,
    *,
    ca_pem: bytes,
    cert_pem: bytes,
    key_pem: bytes,
    run: str,
    identities: Sequence[str],
    router_endpoint: str,
    peer_endpoint: str | None = None,
) -> dict:
    """The Zenoh config of one identity: the router listens with mutual TLS and enforces the
    access rules; everyone else is its client, or with ``peer_endpoint`` a peer listening
    there (mutual TLS too) that enforces the rules of the identities it links to."""
    tls = {
        "root_ca_certificate_base64": _b64(ca_pem),
        "enable_mtls": True,
        "verify_name_on_connect": True,
    }
    if identity == "router":
        tls |= {"listen_certificate_base64": _b64(cert_pem),
                "listen_private_key_base64": _b64(key_pem)}  # fmt: skip
        return {
            "mode": "router",
            "listen": {"endpoints": [router_endpoint]},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"tls": tls}, "shared_memory": {"enabled": False}},
            "access_control": access_rules(run, identities),
        }
    tls |= {"connect_certificate_base64": _b64(cert_pem),
            "connect_private_key_base64": _b64(key_pem)}  # fmt: skip
    if peer_endpoint is not None:
        tls |= {"listen_certificate_base64": _b64(cert_pem),
                "listen_private_key_base64": _b64(key_pem)}  # fmt: skip
        return {
            "mode": "peer",
            "listen": {"endpoints": [peer_endpoint]},
            "connect": {"endpoints": [router_endpoint]},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"tls": tls}, "shared_memory": {"enabled": False}},
            "access_control": peer_access_rules(run, identity, identities),
        }
    return {
        "mode": "client",
        "connect": {"endpoints": [router_endpoint]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": tls}, "shared_memory": {"enabled": False}},
    }


def _write(path: Path, data: bytes, mode: int) -> None:
    from storage.rundir import atomic_write

    atomic_write(path, data)
    os.chmod(path, mode)


def make_certs(
    run: str,
    out: Path,
    *,
    agents: Iterable[int],
    hosts: Sequence[str] = ("localhost", "127.0.0.1"),
    router_endpoint: str | None = None,
    days: int = 365,
    peers: dict[str, str] | None = None,
    overwrite: bool = False,
) -> dict[str, Path]:
    """Write ``ca.pem``/``ca.key``, ``<identity>.pem``/``.key`` and ``<identity>.json5`` for
    every identity of run ``run`` into ``out``; returns the config path of each identity.

    ``hosts`` are the names and addresses clients use to reach the router (its certificate
    must name them); ``router_endpoint`` defaults to ``tls/<first host>:7447``.  ``peers``
    (the peer topology): each identity's own ``tls/HOST:PORT`` listen endpoint, where the
    others dial it (its certificate names HOST); identities not in it listen on
    ``tls/<first host>:<7448 + their index>``.  Without it every process is a client.
    A directory that holds a CA already is refused (its keys would be replaced, and every
    certificate it signed with them) unless ``overwrite``."""
    check_run(run)
    held = [p.name for p in (out / "ca.pem", out / "ca.key") if p.exists()]
    if held and not overwrite:
        raise ValueError(
            f"{out} holds a CA already ({', '.join(held)}): making certificates there would "
            "replace it and every key it signed; give another --out, or --overwrite"
        )
    if not hosts:
        raise ValueError("give at least one router host name or address")
    idents = identity_names(agents)
    endpoint = router_endpoint or f"tls/{hosts[0]}:7447"
    if not endpoint.startswith("tls/"):
        raise ValueError(f"the router endpoint must be a tls/ endpoint, got {endpoint!r}")
    peer_endpoints = None if peers is None else peer_endpoints_of(idents, peers, hosts[0])
    out.mkdir(parents=True, exist_ok=True)
    ca_key, ca_cert = make_ca(run, days)
    ca_pem = _pem_cert(ca_cert)
    _write(out / "ca.pem", ca_pem, 0o644)
    _write(out / "ca.key", _pem_key(ca_key), 0o600)
    configs = {}
    for ident in idents:
        mine = peer_endpoints.get(ident) if peer_endpoints else None
        names = hosts if ident == "router" else (() if mine is None else (_host(mine),))
        key, cert = issue(ca_key, ca_cert, ident, run, names, days)
        cert_pem, key_pem = _pem_cert(cert), _pem_key(key)
        _write(out / f"{ident}.pem", cert_pem, 0o644)
        _write(out / f"{ident}.key", key_pem, 0o600)
        conf = zenoh_config(
            ident, ca_pem=ca_pem, cert_pem=cert_pem, key_pem=key_pem, run=run,
            identities=idents, router_endpoint=endpoint, peer_endpoint=mine,
        )  # fmt: skip
        head = (
            f"// wolfpack run {run}: Zenoh config of identity {ident!r} "
            "(made by `wolfpack certs`; holds a private key: keep it 0600)\n"
        )
        p = out / f"{ident}.json5"
        _write(p, (head + json.dumps(conf, indent=2) + "\n").encode(), 0o600)
        configs[ident] = p
    manifest = {"run": run, "identities": idents, "router_endpoint": endpoint,
                "router_hosts": list(hosts), "topology": "client" if peers is None else "peer",
                "peer_endpoints": peer_endpoints}  # fmt: skip
    _write(out / MANIFEST, (json.dumps(manifest, indent=2) + "\n").encode(), 0o644)
    return configs


MANIFEST = "certs.json"


def _host(endpoint: str) -> str:
    host = endpoint.partition("/")[2].rpartition(":")[0]
    return host.strip("[]")


_UNSPECIFIED = ("0.0.0.0", "::", "")


def peer_endpoints_of(idents: Sequence[str], given: dict[str, str], host: str) -> dict[str, str]:
    """Every identity's (but the router's) peer endpoint: the given one, or
    ``tls/<host>:<7448 + index>``; an error for an identity the run lacks, a non-TLS endpoint,
    or an address nobody can dial (the certificate must name what the others dial)."""
    unknown = set(given) - set(idents) | ({"router"} & set(given))
    if unknown:
        raise ValueError(f"no peer identity {sorted(unknown)} in this run; identities: "
                         f"{', '.join(i for i in idents if i != 'router')}")  # fmt: skip
    out = {}
    for k, ident in enumerate(i for i in idents if i != "router"):
        ep = given.get(ident) or f"tls/{host}:{7448 + k}"
        if not ep.startswith("tls/") or ":" not in ep.partition("/")[2]:
            raise ValueError(f"{ident}: a peer endpoint is tls/HOST:PORT, got {ep!r}")
        if _host(ep) in _UNSPECIFIED:
            raise ValueError(f"{ident}: {ep!r} listens everywhere; give the address or name the "
                             "other hosts dial (its certificate must name it)")  # fmt: skip
        out[ident] = ep
    return out


def check_certs(out: Path, run: str, identities: Sequence[str]) -> dict[str, Path]:
    """The config paths of ``identities`` in a directory made by :func:`make_certs` for
    ``run``; a clear error naming the file if it is not that."""
    out = Path(out)
    mp = out / MANIFEST
    if not mp.is_file():
        raise FileNotFoundError(f"{mp} is missing: make the directory with `wolfpack certs`")
    try:
        manifest = json.loads(mp.read_text())
        made_for = manifest["run"]
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{mp}: not a wolfpack certificate manifest ({exc!r})") from None
    if made_for != run:
        raise ValueError(
            f"{mp}: the certificates were made for run {made_for!r}, not {run!r} (the access "
            f"rules name the run's keys); run `wolfpack certs --run {run}` or pass --run {made_for}"
        )
    paths = {}
    for ident in identities:
        p = out / f"{ident}.json5"
        if not p.is_file():
            raise FileNotFoundError(f"{p} is missing (identity {ident!r} of run {run!r})")
        paths[ident] = p
    return paths
