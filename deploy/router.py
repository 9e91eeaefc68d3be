"""`mvd-cluster router`: a Zenoh router inside a Python process (no `zenohd` needed).

The design in full: docs/design/deploy.router.md.
"""

from __future__ import annotations

import json
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import zenoh
from rich.console import Console
from rich.markup import escape

from mvd.config import ConfigError
from protocol.zenoh_transport import ZenohSettings, ZenohTransport

DEFAULT_LISTEN = ("tcp/127.0.0.1:7447",)
"""Where the router listens without --listen or a config file's endpoints: loopback only."""


def split_endpoints(text: str | None) -> tuple[str, ...]:
    """'tcp/a:1, tls/b:2' -> ('tcp/a:1', 'tls/b:2'); None or '' -> ()."""
    return tuple(e.strip() for e in (text or "").split(",") if e.strip())


def file_endpoints(config_file: str | Path, what: str, mode: str = "router") -> tuple[str, ...]:
    """The `what` ('listen' or 'connect') endpoints a Zenoh json5 file gives a `mode` session.
    Raises ConfigError if Zenoh cannot read the file (syntax, an unknown key...)."""
    try:
        value = json.loads(zenoh.Config.from_file(str(config_file)).get_json(f"{what}/endpoints"))
    except (zenoh.ZError, ValueError) as e:
        raise ConfigError(f"--config={str(config_file)!r} is invalid: {e}") from None
    if isinstance(value, dict):  # per-mode endpoints: {router: [...], peer: [...]}
        value = value.get(mode)
    return tuple(value or ())


def router_settings(
    listen: tuple[str, ...] = (),
    connect: tuple[str, ...] = (),
    config_file: str | Path | None = None,
    *,
    close_timeout_s: float = 5.0,
) -> ZenohSettings:
    """The router's session settings: mode router; `listen`, else the file's listen endpoints,
    else DEFAULT_LISTEN; `connect` (other routers), else the file's. ConfigError if bad."""
    if config_file is not None:
        if not Path(config_file).is_file():
            raise ConfigError(f"--config={str(config_file)!r} is invalid: no such file")
        file_listen = file_endpoints(config_file, "listen")
        mode = json.loads(zenoh.Config.from_file(str(config_file)).get_json("mode") or "null")
        if mode not in (None, "router"):
            raise ConfigError(
                f"--config={str(config_file)!r} is invalid: its mode is {mode!r}, allowed a "
                "router config (mode: 'router', e.g. deploy/zenoh/router-tls.json5)"
            )
    else:
        file_listen = ()
    try:
        return ZenohSettings(
            mode="router",
            listen=listen or (() if file_listen else DEFAULT_LISTEN),
            connect=connect,
            config_file=str(config_file) if config_file is not None else None,
            close_timeout_s=close_timeout_s,
        )
    except ValueError as e:
        option = "--listen" if "listen" in str(e) else "--connect"
        value = ",".join(listen if option == "--listen" else connect)
        raise ConfigError(f"{option}={value!r} is invalid: {e}") from None


def _secured(settings: ZenohSettings, listen: tuple[str, ...]) -> bool:
    """Whether joining needs credentials: TLS listeners that verify clients, or a password."""
    if not settings.config_file:
        return False
    config = zenoh.Config.from_file(settings.config_file)
    mtls = json.loads(config.get_json("transport/link/tls/enable_mtls") or "null") is True
    tls_only = all(e.startswith(("tls/", "quic/")) for e in listen)
    auth = json.loads(config.get_json("transport/auth/usrpwd/dictionary_file") or "null")
    return (mtls and tls_only) or bool(auth)


@dataclass(frozen=True)
class Remote:
    """One session linked to the router."""

    zid: str
    whatami: str  # client | peer | router
    address: str  # the remote end of its link, e.g. tls/10.0.0.7:51234
    identity: str  # its TLS certificate's name, if Zenoh reports one; else ""

    def describe(self) -> str:
        who = f" ({self.identity})" if self.identity else ""
        return f"{self.whatami} {self.zid[:8]} from {self.address}{who}"


def remotes(session: zenoh.Session) -> dict[str, Remote]:
    """The sessions linked to `session` now, by Zenoh id."""
    links = {str(link.zid): link for link in session.info.links()}
    out: dict[str, Remote] = {}
    for t in session.info.transports():
        zid = str(t.zid)
        link = links.get(zid)
        ident = getattr(link, "auth_identifier", None) if link is not None else None
        out[zid] = Remote(
            zid=zid,
            whatami=str(t.whatami).rsplit(".", 1)[-1].lower(),
            address=str(link.dst) if link is not None else "?",
            identity=str(ident) if ident else "",
        )
    return out


def summary(sessions: dict[str, Remote]) -> str:
    """'3 sessions (2 client, 1 peer)'."""
    n = len(sessions)
    kinds = Counter(r.whatami for r in sessions.values())
    parts = ", ".join(f"{c} {k}" for k, c in sorted(kinds.items()))
    return f"{n} session{'s' if n != 1 else ''}" + (f" ({parts})" if parts else "")


def run_router(
    settings: ZenohSettings,
    stop: threading.Event,
    *,
    console: Console | None = None,
    interval_s: float = 10.0,
    poll_s: float = 0.5,
) -> dict[str, Remote]:
    """Open the router, report sessions joining and leaving at once and a summary every
    `interval_s`, until `stop` is set; then close (within `settings.close_timeout_s`).
    Returns the sessions linked at the end. RuntimeError if the router cannot open (a busy
    port, an unreadable certificate...)."""
    console = console or Console()
    listen = settings.listen or (
        file_endpoints(settings.config_file, "listen") if settings.config_file else ()
    )
    transport = ZenohTransport(settings)
    seen: dict[str, Remote] = {}
    try:
        zid = str(transport.session.zid())
        where = ", ".join(listen) or "(no listen endpoint)"
        config = f", config {settings.config_file}" if settings.config_file else ""
        console.print(f"router {zid} listening on {escape(where)}{escape(config)}; Ctrl-C stops")
        if any("0.0.0.0" in e or "[::]" in e for e in listen) and not _secured(settings, listen):
            console.print(
                "[yellow]warning:[/] listening on every interface without TLS or auth: anyone "
                "who reaches the port can join (deploy/zenoh/router-tls.json5)"
            )
        last_summary = time.monotonic()
        while not stop.is_set():
            now_sessions = remotes(transport.session)
            for z in now_sessions.keys() - seen.keys():
                console.print(f"[green]+[/] {escape(now_sessions[z].describe())}")
            for z in seen.keys() - now_sessions.keys():
                console.print(f"[red]-[/] {escape(seen[z].describe())}")
            seen = now_sessions
            now = time.monotonic()
            if now - last_summary >= interval_s:
                console.print(f"{time.strftime('%H:%M:%S')} router {zid[:8]}: {summary(seen)}")
                last_summary = now
            stop.wait(poll_s)
        console.print(f"stopping: {summary(seen)}")
    finally:
        transport.close()
    return seen
