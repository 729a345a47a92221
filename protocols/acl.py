"""The zenoh access control of a secure deployment, generated from the key table.

:data:`protocols.keys.KEY_TABLE` says which role owns each key and which roles
may subscribe to it or query it; :func:`access_control` turns that into the
``access_control`` section of a zenoh 1.x router (``apprentice acl``,
``apprentice router --acl-namespace NS``). Every role is one usrpwd user name,
the default permission is deny, and each role gets allow rules only:

* put K: ingress ``put`` K; egress ``declare_subscriber`` of every subscription
  that may receive K (a client's publisher sends nothing until it has heard of
  a matching subscriber);
* subscribe E: ingress ``declare_subscriber`` E; egress ``put`` E;
* answer K (a queryable): ingress ``declare_queryable`` K and ``reply`` K;
  egress ``query`` K;
* query K: ingress ``query`` K; egress ``reply`` K (a client sends its queries
  to the router whether or not it has heard of a queryable);
* token K: ingress ``liveliness_token`` K;
* watch E (tokens): ingress ``declare_liveliness_subscriber`` E; egress
  ``liveliness_token`` E;
* liveliness_query E: ingress ``liveliness_query`` E; egress ``liveliness_token`` E.

Ingress is what a session sends to the router, egress what the router sends
to it. No role may ``delete``.

zenoh decides by inclusion (``authorization.rs``, ``policy_decision_point``):
a message on key expression X is allowed when one of the session's allow
rules *includes* X. A wildcard put or query therefore passes only when a rule
covers the whole wildcard: the learner's ``<ns>/robots/learner/cmd`` does not
include ``<ns>/robots/*/cmd`` or ``<ns>/**``, so the router drops those at
ingress. (With ``default_permission: "allow"`` and deny rules it is the other
way round: a deny rule on ``robots/expert/cmd`` does not include the wildcard
either, and the wildcard put goes through.) :func:`decide` is that decision in
Python, for tests and for ``apprentice acl --decide``.

Not covered: declarations. A publisher must hear of the subscriptions that may
receive its keys, the recorder's ``<ns>/**`` among them, and a rule that
includes ``<ns>/**`` includes every expression: every publishing role may be
told of any subscription (its key expression, never data) that meets a
publisher it declares - and declaring a publisher needs no permission. A
session's own subscribers, queryables and tokens are matched inside the
session, past the router. Sessions must be zenoh clients of the router
(``mode = "client"``): the router enforces the rules on its own links only,
and peers linked to one another directly would bypass it.
"""

from __future__ import annotations

import json
import re
import secrets
from collections.abc import Iterable, Mapping
from typing import Any

import zenoh

from .keys import (
    DEFAULT_NS,
    KEY_TABLE,
    OBSERVED,
    ROBOTS,
    Grant,
    KeyUse,
    key_grants,
    roles,
    service_names,
)
from .session import toml_document

INGRESS, EGRESS = "ingress", "egress"
FLOWS = (INGRESS, EGRESS)
MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)
"""zenoh 1.x ``AclMessage`` values (``access_control.rules[].messages``)."""

OP_MESSAGES: dict[str, tuple[tuple[str, str], ...]] = {
    "put": ((INGRESS, "put"),),
    "subscribe": ((INGRESS, "declare_subscriber"), (EGRESS, "put")),
    "answer": ((INGRESS, "declare_queryable"), (EGRESS, "query"), (INGRESS, "reply")),
    "query": ((INGRESS, "query"), (EGRESS, "reply")),
    "token": ((INGRESS, "liveliness_token"),),
    "watch": ((INGRESS, "declare_liveliness_subscriber"), (EGRESS, "liveliness_token")),
    "liveliness_query": ((INGRESS, "liveliness_query"), (EGRESS, "liveliness_token")),
}
"""The (flow, message) pairs each kind of grant allows (module docstring)."""


def _ke(expr: str) -> zenoh.KeyExpr:
    try:
        return zenoh.KeyExpr(expr)
    except Exception as e:  # zenoh.ZError
        why = re.sub(r"\s+at /\S+\.rs:\d+\.?", "", str(e)).strip()
        raise ValueError(f"{expr!r} is not a key expression ({why})") from None


def _minimal(keys: Iterable[str]) -> list[str]:
    """The key expressions that no other one of the set includes, sorted."""
    uniq = sorted(set(keys))
    kes = {k: _ke(k) for k in uniq}
    return [k for k in uniq if not any(o != k and kes[o].includes(kes[k]) for o in uniq)]


def role_permissions(grants: Iterable[Grant]) -> dict[str, dict[tuple[str, str], list[str]]]:
    """Per role: (flow, message) -> the key expressions allowed (minimal under inclusion)."""
    grants = tuple(grants)
    subscriptions = [g.key for g in grants if g.op == "subscribe"]
    acc: dict[str, dict[tuple[str, str], set[str]]] = {}
    for g in grants:
        perms = acc.setdefault(g.role, {})
        for pair in OP_MESSAGES[g.op]:
            perms.setdefault(pair, set()).add(g.key)
        if g.op == "put":
            ke = _ke(g.key)
            seen = {s for s in subscriptions if _ke(s).intersects(ke)}
            if seen:
                perms.setdefault((EGRESS, "declare_subscriber"), set()).update(seen)
    return {role: {pair: _minimal(keys) for pair, keys in sorted(perms.items())} for role, perms in sorted(acc.items())}


def access_control(
    namespaces: Iterable[str] = (DEFAULT_NS,),
    robots: tuple[str, ...] = ROBOTS,
    *,
    cert_common_names: bool = False,
) -> dict[str, Any]:
    """zenoh 1.x ``access_control`` for these namespaces: default deny, allow rules per role,
    one subject (usrpwd user name = role name) and one policy per role.

    ``cert_common_names``: under mutual TLS, a role's subject also names its client
    certificate's common name (the role's name, ``apprentice certs``); zenoh matches a
    subject when the session matches every property it lists, so a session then needs
    the role's certificate *and* its password."""
    perms = role_permissions(key_grants(tuple(dict.fromkeys(namespaces)), robots))
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for role in roles(robots):
        if role not in perms:
            continue
        ids: list[str] = []
        for flow in FLOWS:
            by_keys: dict[tuple[str, ...], list[str]] = {}
            for (f, message), allowed in perms[role].items():
                if f == flow:
                    by_keys.setdefault(tuple(allowed), []).append(message)
            for key_exprs, messages in sorted(by_keys.items(), key=lambda kv: MESSAGES.index(kv[1][0])):
                msgs = sorted(messages, key=MESSAGES.index)
                rule_id = f"{role}:{flow}:{'+'.join(msgs)}"
                rules.append(
                    {"id": rule_id, "permission": "allow", "flows": [flow], "messages": msgs, "key_exprs": [*key_exprs]}
                )
                ids.append(rule_id)
        subject: dict[str, Any] = {"id": role, "usernames": [role]}
        if cert_common_names:
            subject["cert_common_names"] = [role]
        subjects.append(subject)
        policies.append({"id": role, "rules": ids, "subjects": [role]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


# ------------------------------------------------------------------ decide


def decide(
    acl: Mapping[str, Any],
    username: str | None,
    flow: str,
    message: str,
    key_expr: str,
    *,
    cert_common_name: str | None = None,
) -> bool:
    """Whether a router with ``acl`` lets ``message`` on ``key_expr`` pass on ``flow`` of a session
    authenticated as ``username`` (None: no credentials) with a client certificate of
    ``cert_common_name`` (None: none) - zenoh 1.x's decision, in Python: a session matches a
    subject when it matches every property the subject lists;
    for each subject the session matches, a deny rule including the key denies; else with
    default allow it passes; else it passes when an allow rule includes the key. No subject
    with a policy: the default permission."""
    if flow not in FLOWS or message not in MESSAGES:
        raise ValueError(f"flow {flow!r} / message {message!r}: expected one of {FLOWS} / {MESSAGES}")
    default_allow = bool(acl.get("default_permission", "deny") == "allow")
    if not acl.get("enabled", False):
        return True
    ke = _ke(key_expr)
    rules = {r["id"]: r for r in acl.get("rules", [])}
    subjects = [s["id"] for s in acl.get("subjects", []) if _matches(s, username, cert_common_name)]
    policy_rules: dict[str, list[Mapping[str, Any]]] = {}
    for p in acl.get("policies", []):
        for s in p["subjects"]:
            policy_rules.setdefault(s, []).extend(rules[r] for r in p["rules"])
    if not policy_rules:
        return default_allow
    decision = default_allow
    for subject in subjects:
        if subject not in policy_rules:
            decision = default_allow
            if decision:
                return True
            continue
        relevant = [
            r
            for r in policy_rules[subject]
            if flow in r.get("flows", FLOWS)
            and message in r["messages"]
            and any(_ke(k).includes(ke) for k in r["key_exprs"])
        ]
        if any(r["permission"] == "deny" for r in relevant):
            decision = False
            continue
        if default_allow or any(r["permission"] == "allow" for r in relevant):
            return True
        decision = False
    return decision


def _matches(subject: Mapping[str, Any], username: str | None, cert_common_name: str | None) -> bool:
    if "usernames" in subject and username not in subject["usernames"]:
        return False
    if "cert_common_names" in subject and cert_common_name not in subject["cert_common_names"]:
        return False
    return "usernames" in subject or "cert_common_names" in subject


def can_deliver(acl: Mapping[str, Any], publisher: str, key: str, subscriber: str, subscription: str) -> bool:
    """Whether a put on ``key`` by a session of ``publisher`` reaches a subscriber of ``subscriber``
    that declared ``subscription``: the declaration must pass in, be told to the publisher
    (write-side filtering), the put must pass in and go out to the subscriber."""
    return (
        _ke(subscription).intersects(_ke(key))
        and decide(acl, subscriber, INGRESS, "declare_subscriber", subscription)
        and decide(acl, publisher, EGRESS, "declare_subscriber", subscription)
        and decide(acl, publisher, INGRESS, "put", key)
        and decide(acl, subscriber, EGRESS, "put", key)
    )


def can_query(acl: Mapping[str, Any], querier: str, key: str, answerer: str, queryable: str) -> bool:
    """Whether a query on ``key`` by ``querier`` reaches a queryable ``queryable`` of ``answerer``
    and its reply (on ``key``) comes back."""
    return (
        _ke(queryable).intersects(_ke(key))
        and decide(acl, answerer, INGRESS, "declare_queryable", queryable)
        and decide(acl, querier, INGRESS, "query", key)
        and decide(acl, answerer, EGRESS, "query", key)
        and decide(acl, answerer, INGRESS, "reply", key)
        and decide(acl, querier, EGRESS, "reply", key)
    )


# ------------------------------------------------------------------ output


def _json(v: Any, indent: str = "") -> str:
    """JSON with objects and lists of objects one entry a line, lists of scalars on one line."""
    inner = indent + "  "
    if isinstance(v, dict):
        items = [f"{inner}{json.dumps(k)}: {_json(x, inner)}" for k, x in v.items()]
        return "{\n" + ",\n".join(items) + f"\n{indent}}}" if items else "{}"
    if isinstance(v, list) and any(isinstance(x, dict | list) for x in v):
        return "[\n" + ",\n".join(f"{inner}{_json(x, inner)}" for x in v) + f"\n{indent}]"
    return json.dumps(v)


def render_json5(acl: Mapping[str, Any]) -> str:
    """A zenoh configuration (JSON, which is JSON5) holding only ``access_control``."""
    return _json({"access_control": dict(acl)}) + "\n"


def render_toml(acl: Mapping[str, Any], table: str = "zenoh.access_control") -> str:
    """``[zenoh.access_control]`` with its arrays of tables, for a deploy TOML."""
    doc: dict[str, Any] = dict(acl)
    for name in reversed(table.split(".")):
        doc = {name: doc}
    return toml_document(doc)


def _entry_md(entry: str, row: KeyUse) -> str:
    if entry.startswith("{"):
        return "its own role" if row.placeholder == "service" else "its robot's controller"
    role, _, value = entry.partition("@")
    if value.startswith("*"):
        return f"{role} (every other `{value[1:]}`, in a team of two or more)"
    if value:
        return f"{role} (`{value}` only)"
    return f"{role} (every `{{{row.placeholder}}}`)" if row.placeholder else role


def render_markdown(robots: tuple[str, ...] = ROBOTS) -> str:
    """The key table and the roles, as docs/interfaces.md shows them (``apprentice acl --markdown``)."""
    out = [
        "| key (under `<ns>/`) | `Keys.` | kind | owner (puts / answers / declares) | may subscribe | may query "
        "| what |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in KEY_TABLE:
        owner = _entry_md(row.owner, row) if row.owner else "no one"
        subs = ", ".join(_entry_md(e, row) for e in row.subscribe) or "—"
        qs = ", ".join(_entry_md(e, row) for e in row.query) or "—"
        out.append(f"| `{row.key}` | `{row.builder}` | {row.kind} | {owner} | {subs} | {qs} | {row.about} |")
    names = service_names(robots)
    out += [
        "",
        "| role = zenoh user | runs | `alive/service/` names |",
        "|---|---|---|",
    ]
    for role, what in roles(robots).items():
        svc = ", ".join(f"`{n}`" for n in names.get(role, ())) or "—"
        out.append(f"| `{role}` | {what} | {svc} |")
    out += [
        "",
        f"Robots: {', '.join(f'`{r}`' for r in robots)} (each robot's controller runs as the role of its name); "
        f"the observer watches {', '.join(f'`{t}`' for t in OBSERVED)}. "
        "Keys of the recorder's `**` row reach it through one subscription to everything.",
    ]
    return "\n".join(out) + "\n"


DOC_BEGIN = "<!-- key-table: generated by `apprentice acl --markdown` from protocols/keys.py; do not edit -->"
DOC_END = "<!-- key-table: end -->"


def doc_with_table(doc: str, robots: tuple[str, ...] = ROBOTS) -> str:
    """``doc`` with the text between :data:`DOC_BEGIN` and :data:`DOC_END` replaced by the table."""
    head, sep, rest = doc.partition(DOC_BEGIN)
    _, sep2, tail = rest.partition(DOC_END)
    if not sep or not sep2:
        raise ValueError("the markers of the generated key table are missing")
    return f"{head}{DOC_BEGIN}\n{render_markdown(robots)}{DOC_END}{tail}"


# ------------------------------------------------------------------ credentials


def new_credentials(robots: tuple[str, ...] = ROBOTS) -> dict[str, str]:
    """A fresh random password per role (URL-safe, no ':')."""
    return {role: secrets.token_urlsafe(18) for role in roles(robots)}


def users_txt(creds: Mapping[str, str]) -> str:
    """The router's usrpwd ``dictionary_file``: ``user:password`` lines."""
    return "".join(f"{user}:{password}\n" for user, password in creds.items())


def client_deploy(
    role: str, password: str, namespace: str, connect: Iterable[str], tls: Mapping[str, Any] | None = None
) -> str:
    """A client deploy TOML (``--config``) that connects to the router as ``role``; ``tls``: its
    ``[zenoh.transport.link.tls]`` (certificate paths relative to the deploy file)."""
    transport: dict[str, Any] = {"auth": {"usrpwd": {"user": role, "password": password}}}
    if tls:
        transport["link"] = {"tls": dict(tls)}
    zenoh = {"mode": "client", "connect": list(connect), "listen": [], "multicast_scouting": False}
    return toml_document(
        {"namespace": namespace, "zenoh": {**zenoh, "transport": transport}},
        comment=f"Session of role {role!r}: a zenoh client of the secure router (generated by apprentice acl).",
    )
