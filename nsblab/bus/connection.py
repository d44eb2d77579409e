"""The lab file's ``zenoh`` section → a Zenoh 1.x configuration and an open session.

``zenoh_config(lab.zenoh, …)`` maps the lab file onto Zenoh's JSON5 configuration:

- ``mode`` peer / client / router; ``listen`` and ``connect`` endpoints (a per-process override
  adds to them, or replaces them with ``replace_endpoints=True``). An empty listen list means
  *no* listener: Zenoh's own default (every interface, a random or the 7447 port) never applies.
- multicast scouting (off by default, so runs on one machine never cross-talk) and gossip
  scouting (on by default: peers that connect to one neighbour learn each other's listen
  endpoints and mesh; Zenoh peers do not forward between two other peers).
- user/password authentication (``transport.auth.usrpwd``): user and password from the lab
  file, overridden by ``NSBLAB_ZENOH_USER`` / ``NSBLAB_ZENOH_PASSWORD`` or arguments; the
  accepting side (router, or listening peer) checks them against ``dictionary_file``
  (``user:password`` lines).
- TLS / mTLS files (``transport.link.tls``) for ``tls/host:port`` endpoints.
- access control (``access_control``): each lab rule becomes a Zenoh rule, a subject of its
  users and a policy joining the two. It is enforced where sessions are accepted (router and
  peer modes); a client never applies it (its only remote, the router, has no user name, so a
  default-deny list would block everything).
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Literal

import zenoh

from nsblab.bus.keys import check_chunk
from nsblab.config.loader import deep_merge
from nsblab.config.schema import Zenoh
from nsblab.errors import UserError

ENV_USER = "NSBLAB_ZENOH_USER"
ENV_PASSWORD = "NSBLAB_ZENOH_PASSWORD"
Mode = Literal["peer", "client", "router"]


class BusError(UserError):
    """The bus cannot be set up as configured: names the field, or what Zenoh said."""


def zenoh_config(
    zc: Zenoh,
    *,
    node: str | None = None,
    mode: Mode | None = None,
    listen: Iterable[str] = (),
    connect: Iterable[str] = (),
    replace_endpoints: bool = False,
    user: str | None = None,
    password: str | None = None,
    env: Mapping[str, str] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The Zenoh JSON configuration of one process (a plain dict; see the module docstring).

    ``extra`` is raw Zenoh configuration deep-merged last (e.g. ``{"adminspace": …}``).
    """
    env = os.environ if env is None else env
    mode = mode or zc.mode
    listen, connect = list(listen), list(connect)
    if not replace_endpoints:
        listen, connect = [*zc.listen, *listen], [*zc.connect, *connect]
    if mode == "client" and not connect and not zc.multicast_scouting:
        raise BusError("zenoh.connect: a client needs a router to connect to (or scouting)")
    config: dict[str, Any] = {
        "mode": mode,
        "listen": {"endpoints": listen},
        "connect": {"endpoints": connect},
        "scouting": {
            # Nothing to wait for without multicast: open at once instead of after 500 ms.
            **({} if zc.multicast_scouting else {"delay": 0}),
            "multicast": {"enabled": zc.multicast_scouting},
            "gossip": {"enabled": zc.gossip_scouting},
        },
    }
    if node is not None:
        config["metadata"] = {"name": check_chunk("node name", node)}
    transport = _transport(zc, mode, listen, user, password, env)
    if transport:
        config["transport"] = transport
    if zc.acl is not None and mode != "client":
        config["access_control"] = _access_control(zc)
    return deep_merge(config, dict(extra)) if extra else config


def build_config(zc: Zenoh, **kwargs: Any) -> zenoh.Config:
    """``zenoh_config`` as a ``zenoh.Config``; BusError if Zenoh rejects it."""
    try:
        return zenoh.Config.from_json5(json.dumps(zenoh_config(zc, **kwargs)))
    except zenoh.ZError as exc:
        raise BusError(f"zenoh: invalid configuration: {_zenoh_reason(exc)}") from None


def open_session(zc: Zenoh, **kwargs: Any) -> zenoh.Session:
    """Open a Zenoh session for ``zc`` (arguments as ``zenoh_config``); BusError on failure.

    A client fails at once when no router accepts it (unreachable, wrong credentials, TLS
    refused); a peer opens anyway and keeps trying its connect endpoints in the background.
    """
    config = build_config(zc, **kwargs)
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        raise BusError(f"zenoh: cannot open session: {_zenoh_reason(exc)}") from None


def _transport(
    zc: Zenoh,
    mode: Mode,
    listen: list[str],
    user: str | None,
    password: str | None,
    env: Mapping[str, str],
) -> dict[str, Any]:
    transport: dict[str, Any] = {}
    usrpwd = _usrpwd(zc, mode, user, password, env)
    if usrpwd:
        transport["auth"] = {"usrpwd": usrpwd}
    if zc.tls is not None:
        transport["link"] = {"tls": _tls(zc, listen)}
    return transport


def _tls(zc: Zenoh, listen: list[str]) -> dict[str, Any]:
    """The TLS files this process uses; the server pair only where it listens on TLS.

    One lab file serves the router and every client, and a client machine need not hold the
    router's private key.
    """
    assert zc.tls is not None
    tls = zc.tls.model_dump(exclude_none=True)
    if not any(e.startswith(("tls/", "quic/")) for e in listen):
        tls.pop("listen_certificate", None)
        tls.pop("listen_private_key", None)
    for name, value in tls.items():
        if name != "enable_mtls" and not Path(value).is_file():
            raise BusError(f"zenoh.tls.{name}: no such file: {value}")
    return tls


def _usrpwd(
    zc: Zenoh, mode: Mode, user: str | None, password: str | None, env: Mapping[str, str]
) -> dict[str, str]:
    auth = zc.auth
    user = user or env.get(ENV_USER) or (auth.user if auth else None)
    password = password or env.get(ENV_PASSWORD) or (auth.password if auth else None)
    out: dict[str, str] = {}
    if (user is None) != (password is None):
        missing = "password" if password is None else "user"
        env_name = ENV_PASSWORD if password is None else ENV_USER
        raise BusError(f"zenoh.auth.{missing}: not set (in the lab file or {env_name})")
    if user is not None and password is not None:
        out = {"user": user, "password": password}
    dictionary = auth.dictionary_file if auth else None
    if dictionary is not None and mode != "client":
        if not Path(dictionary).is_file():
            raise BusError(f"zenoh.auth.dictionary_file: no such file: {dictionary}")
        out["dictionary_file"] = dictionary
    if auth is not None and not out:
        raise BusError(f"zenoh.auth: no user/password (set them or {ENV_USER}/{ENV_PASSWORD})")
    return out


def _access_control(zc: Zenoh) -> dict[str, Any]:
    """Each lab rule → a Zenoh rule, a subject (its users) and a policy linking them."""
    acl = zc.acl
    assert acl is not None
    rules, subjects, policies = [], [], []
    for rule in acl.rules:
        rules.append(
            {
                "id": rule.id,
                "permission": rule.permission,
                "messages": list(rule.messages),
                "flows": list(rule.flows),
                "key_exprs": list(rule.key_exprs),
            }
        )
        subjects.append({"id": f"{rule.id}.users", "usernames": list(rule.users)})
        policies.append(
            {"id": f"{rule.id}.policy", "rules": [rule.id], "subjects": [f"{rule.id}.users"]}
        )
    return {
        "enabled": acl.enabled,
        "default_permission": acl.default_permission,
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _zenoh_reason(exc: BaseException) -> str:
    # Zenoh appends the Rust source location ("at /root/.cargo/…rs:447."): not for users.
    return re.sub(r"\s+at /\S+\.rs:\d+\.?\s*$", "", str(exc)).strip()


# --- payload bounds ---------------------------------------------------------------------------
