"""Access control of a secure run, derived from the key table (:data:`bus.keys.ROUTES`).

An identity is a process role with its id where it has one: ``world``, ``agent-<id>``,
``approximator``, ``viewer`` (the certificate's common name, see ``deploy/certs.py``).  What
each may do is what the key table grants its role; on a key that names an agent
(``agent/{id}/...``) an agent is granted its own id only, every other role every agent
(``agent/*/...``).  Everyone may declare its own liveliness token and watch everyone's.

The same rules serve both topologies of a secure run.  Zenoh checks them on every node that has
them, per link, against the certificate common name of the node at the other end: ingress is
what that node sends here, egress what is sent to it.  The router checks every identity
(:func:`access_rules`); in the peer topology each process checks the identities it links to
directly as well (:func:`peer_access_rules`), and grants the router, which relays for clients
and for peers not yet linked, :func:`relay_grants`: what some identity of the run may do.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from bus.keys import AGENT, APPROXIMATOR, PREFIX, ROUTES, VIEWER, WORLD, check_run


@dataclass(frozen=True)
class Grants:
    """What one identity may send (ingress) and be sent (egress); keys relative to the run."""

    put: tuple[str, ...] = ()  # keys it may publish
    subscribe: tuple[str, ...] = ()  # keys it may subscribe to (and so be sent)
    query: tuple[str, ...] = ()  # queryables it may query (and get replies from)
    serve: tuple[str, ...] = ()  # queryables it may declare (and answer)
    token: tuple[str, ...] = ()  # liveliness tokens it may declare


def identity_names(agents: Iterable[int]) -> list[str]:
    """The identities of a run with these agents."""
    return [WORLD, *(f"{AGENT}-{i}" for i in agents), APPROXIMATOR, VIEWER]


def _role(identity: str) -> tuple[str, str | None]:
    if identity.startswith(f"{AGENT}-"):
        rest = identity.removeprefix(f"{AGENT}-")
        if rest.isdigit():
            return AGENT, rest
    if identity in (WORLD, APPROXIMATOR, VIEWER):
        return identity, None
    raise ValueError(
        f"unknown identity {identity!r}: one of world, agent-<id>, approximator, viewer"
    )


def grants(identity: str) -> Grants:
    """The access of ``identity``, from the key table."""
    role, own = _role(identity)
    rights: dict[str, list[str]] = {"put": [], "sub": [], "serve": [], "query": []}
    for route in ROUTES.values():
        for right, keys in rights.items():
            if role not in getattr(route, right):
                continue
            if "{id}" not in route.key:
                keys.append(route.key)
            elif role == AGENT:
                keys.append(route.key.replace("{id}", own))
            else:
                keys.append(route.key.replace("{id}", "*"))
    token = f"alive/{role}/{own if own is not None else ('*' if role == VIEWER else '0')}"
    return Grants(
        put=tuple(rights["put"]),
        subscribe=tuple(rights["sub"]),
        query=tuple(rights["query"]),
        serve=tuple(rights["serve"]),
        token=(token,),
    )


def relay_grants() -> Grants:
    """The union of every role's grants, every agent's keys included (``agent/*/...``): what a
    router may carry to or from a peer on behalf of the run's identities (each of which it
    checks with its own grants before it relays)."""
    rights: dict[str, list[str]] = {"put": [], "sub": [], "serve": [], "query": []}
    for route in ROUTES.values():
        for right, keys in rights.items():
            if getattr(route, right):
                keys.append(route.key.replace("{id}", "*"))
    return Grants(
        put=tuple(rights["put"]),
        subscribe=tuple(rights["sub"]),
        query=tuple(rights["query"]),
        serve=tuple(rights["serve"]),
        token=("alive/**",),
    )


def _rule_table(g: Grants) -> list[tuple[str, str, list[str], tuple[str, ...]]]:
    """(rule name, flow, message types, keys) of one identity's grants."""
    return [
        # what it sends
        ("put", "ingress", ["put"], g.put),
        ("subscribe", "ingress", ["declare_subscriber"], g.subscribe),
        ("query", "ingress", ["query"], g.query),
        ("serve", "ingress", ["declare_queryable", "reply"], g.serve),
        ("token", "ingress", ["liveliness_token"], g.token),
        (
            "watch",
            "ingress",
            ["declare_liveliness_subscriber", "liveliness_query"],
            ("alive/**",),
        ),
        # what it is sent: samples it subscribed to, replies to its queries, queries to its
        # queryables, and the declarations of the run (so publishers know who listens)
        ("receive", "egress", ["put"], g.subscribe),
        ("replies", "egress", ["reply"], g.query),
        ("queries", "egress", ["query"], g.serve),
        (
            "declarations",
            "egress",
            ["declare_subscriber", "declare_queryable", "liveliness_token"],
            ("**",),
        ),
    ]


def access_rules(run: str, identities: Sequence[str], *, relays: Sequence[str] = ()) -> dict:
    """Zenoh's ``access_control`` section for ``identities`` of ``run``: deny by default,
    then each identity's grants (subjects by certificate common name, on TLS links only);
    ``relays`` (common names, e.g. ``router``) get :func:`relay_grants`."""
    root = f"{PREFIX}/{check_run(run)}"

    def keys(rel: Iterable[str]) -> list[str]:
        return [f"{root}/{k}" for k in rel]

    rules, subjects, policies = [], [], []
    for ident in [*identities, *relays]:
        if ident == "router" and ident not in relays:
            continue
        mine = []
        for name, flow, messages, rel in _rule_table(
            relay_grants() if ident in relays else grants(ident)
        ):
            if rel:
                rules.append(
                    {
                        "id": f"{ident}:{name}",
                        "permission": "allow",
                        "flows": [flow],
                        "messages": messages,
                        "key_exprs": keys(rel),
                    }
                )
                mine.append(rules[-1]["id"])
        subjects.append({"id": ident, "cert_common_names": [ident], "link_protocols": ["tls"]})
        policies.append({"id": ident, "rules": mine, "subjects": [ident]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def peer_access_rules(run: str, own: str, identities: Sequence[str]) -> dict:
    """The ``access_control`` section of identity ``own`` as a peer: the grants of every other
    identity of the run, and the router's as a relay.  A second process holding ``own``'s
    certificate is granted nothing here (only the router would let it in)."""
    others = [i for i in identities if i not in (own, "router")]
    return access_rules(run, others, relays=("router",))
