"""Per-role access control with Zenoh's own mechanisms, generated from `keys.wiring()`.

The design in full: docs/design/protocol.access.md.
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from protocol.keys import check_name, check_role, wiring

DICTIONARY_FILE = "credentials.txt"
"""The router's `usrpwd` dictionary ("user:password" lines)."""
MANIFEST_FILE = "access.json"
"""Run id and every principal's user and password (read by `client_overrides`)."""

PER_PROCESS_ROLES = ("actor",)
"""Roles whose every process has its own user (and may publish under its own id only)."""


@dataclass(frozen=True)
class Principal:
    """Who a session is: a role, and for per-process roles (actors) its process id."""

    role: str
    process_id: str | None = None
    """`actor0`...; None for roles whose processes share one user (evaluator, status, ...)."""

    def __post_init__(self) -> None:
        check_role(self.role)
        if self.process_id is not None:
            check_name(self.process_id, "process id")
        if (self.role in PER_PROCESS_ROLES) != (self.process_id is not None):
            raise ValueError(
                f"principal {self.role!r} needs a process id exactly when its role is one of "
                f"{', '.join(PER_PROCESS_ROLES)} (got {self.process_id!r})"
            )

    @property
    def user(self) -> str:
        """The Zenoh username and certificate name: the role, or `role-process_id` ('-' never
        occurs in a role; `deploy/zenoh/make_certs.sh --clients` accepts the name)."""
        return self.role if self.process_id is None else f"{self.role}-{self.process_id}"


def run_principals(n_actors: int, actor_ids: Sequence[str] | None = None) -> tuple[Principal, ...]:
    """Every principal of a run with `n_actors` actors (ids `actor0`... unless given)."""
    ids = list(actor_ids) if actor_ids is not None else [f"actor{i}" for i in range(n_actors)]
    shared = ("learner", "evaluator", "supervisor", "status", "policy_server", "client")
    return (*(Principal("actor", a) for a in ids), *(Principal(r) for r in shared))


def principal_for(role: str, process_id: str | None = None) -> Principal:
    """The principal a process of `role` (with id `process_id`) authenticates as."""
    return Principal(role, process_id if role in PER_PROCESS_ROLES else None)


# -- the policy ------------------------------------------------------------------------------

_Grant = tuple[str, str, str]
"""(flow, message, key expression)."""


def _fill(key: str, p: Principal) -> str:
    """A wiring key with its placeholders set for principal `p` (`*` where `p` may use any)."""
    own = p.process_id or "*"
    return (
        key.replace("<actor_id>", own if p.role == "actor" else "*")
        .replace("<role>", p.role)
        .replace("<id>", own)
        .replace("<camera_set>", "*")
    )


def grants(run: str, p: Principal) -> list[_Grant]:
    """What `p` may do on the router, from `wiring(run)`: (flow, message, key expr) triples."""
    out: list[_Grant] = []
    for w in wiring(run):
        if p.role in w.publishers:
            key = _fill(w.key, p)
            if w.kind == "put":
                out += [
                    ("ingress", "put", key),
                    ("ingress", "delete", key),
                    ("egress", "declare_subscriber", w.subscribe),
                ]
            elif w.kind == "queryable":
                out += [
                    ("ingress", "declare_queryable", key),
                    ("egress", "query", key),
                    ("ingress", "reply", key),
                ]
            else:
                out += [("ingress", "liveliness_token", key)]
        if p.role in w.subscribers:
            sub = w.subscribe
            if w.kind == "put":
                out += [
                    ("ingress", "declare_subscriber", sub),
                    ("egress", "put", sub),
                    ("egress", "delete", sub),
                ]
            elif w.kind == "queryable":
                out += [
                    ("ingress", "query", sub),
                    ("egress", "reply", sub),
                    ("egress", "declare_queryable", sub),
                ]
            else:
                out += [
                    ("ingress", "declare_liveliness_subscriber", sub),
                    ("ingress", "liveliness_query", sub),
                    ("egress", "liveliness_token", sub),
                ]
    return list(dict.fromkeys(out))  # unique, in wiring order


Match = Literal["usernames", "cert_common_names"]


def access_control(
    run: str, principals: Iterable[Principal], *, match: Match = "usernames"
) -> dict[str, Any]:
    """Zenoh's `access_control` config: default deny, one rule per (principal, flow, message)
    with the key expressions `grants` gives, one subject and one policy per principal. A
    subject is the principal's usrpwd user, or with `match="cert_common_names"` (mutual TLS, a
    certificate per role) the common name of its certificate, which must be `Principal.user`."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for p in principals:
        by_kind: dict[tuple[str, str], list[str]] = {}
        for flow, message, key in grants(run, p):
            by_kind.setdefault((flow, message), []).append(key)
        ids = []
        for (flow, message), key_exprs in by_kind.items():
            rid = f"{p.user}:{flow}:{message}"
            rules.append(
                {
                    "id": rid,
                    "permission": "allow",
                    "flows": [flow],
                    "messages": [message],
                    "key_exprs": key_exprs,
                }
            )
            ids.append(rid)
        subjects.append({"id": p.user, match: [p.user]})
        policies.append({"id": p.user, "rules": ids, "subjects": [p.user]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


# -- credentials -----------------------------------------------------------------------------


def _write_private(path: Path, text: str) -> None:
    """Write `text` to `path` readable by this user only (0600 from creation, then renamed)."""
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, 0o600)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_credentials(folder: str | Path, run: str, principals: Iterable[Principal]) -> Path:
    """Create or update the access folder of run `run`: a password per principal (kept for
    principals already there, so restarted and joining processes still get in), the router's
    dictionary and the manifest, all mode 0600 in a folder of mode 0700. Returns the folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True, mode=0o700)
    os.chmod(folder, 0o700)
    check_name(run, "run id")
    old: dict[str, Any] = {}
    if (folder / MANIFEST_FILE).is_file():
        old = json.loads((folder / MANIFEST_FILE).read_text())
        if old.get("run_id") != run:  # another run's passwords must not open this one
            old = {}
    users: dict[str, dict[str, Any]] = dict(old.get("users", {}))
    for p in principals:
        if p.user not in users:
            users[p.user] = {
                "role": p.role,
                "process_id": p.process_id,
                "password": secrets.token_urlsafe(24),
            }
    _write_private(
        folder / DICTIONARY_FILE, "".join(f"{u}:{v['password']}\n" for u, v in users.items())
    )
    _write_private(folder / MANIFEST_FILE, json.dumps({"run_id": run, "users": users}, indent=1))
    return folder


@dataclass(frozen=True)
class AccessFolder:
    """What `write_credentials` wrote, read back."""

    path: Path
    run_id: str
    principals: tuple[Principal, ...]
    passwords: dict[str, str]

    @classmethod
    def load(cls, folder: str | Path) -> AccessFolder:
        """Read the folder; ValueError naming what is missing or malformed."""
        path = Path(folder)
        try:
            data = json.loads((path / MANIFEST_FILE).read_text())
            users = data["users"]
            principals = tuple(Principal(v["role"], v["process_id"]) for v in users.values())
            return cls(
                path,
                str(data["run_id"]),
                principals,
                {u: str(v["password"]) for u, v in users.items()},
            )
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ValueError(f"access folder {str(path)!r} is unusable: {e}") from None


def client_overrides(folder: str | Path, principal: Principal) -> tuple[tuple[str, str], ...]:
    """`ZenohSettings.overrides` for a session authenticating as `principal`."""
    access = AccessFolder.load(folder)
    password = access.passwords.get(principal.user)
    if password is None:
        raise ValueError(
            f"access folder {str(access.path)!r} has no credentials for {principal.user!r} "
            f"(it has {', '.join(sorted(access.passwords))})"
        )
    return (
        ("transport/auth/usrpwd/user", json.dumps(principal.user)),
        ("transport/auth/usrpwd/password", json.dumps(password)),
    )


def router_overrides(
    folder: str | Path, *, match: Match = "usernames"
) -> tuple[tuple[str, str], ...]:
    """`ZenohSettings.overrides` for the router: require a user of the dictionary and apply
    the policy of every principal of the folder (regenerated from `wiring()` here); `match`:
    see `access_control` (TLS certificates also need the router's TLS config file)."""
    access = AccessFolder.load(folder)
    acl = access_control(access.run_id, access.principals, match=match)
    return (
        ("transport/auth/usrpwd/dictionary_file", json.dumps(str(access.path / DICTIONARY_FILE))),
        ("access_control", json.dumps(acl)),
    )
