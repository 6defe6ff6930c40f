"""Who may talk to the live server: the ``Host`` and ``Origin`` checks and the protective headers.

A browser lets any page the user visits open a WebSocket to ``127.0.0.1`` and send it frames; the
only thing that tells the server the request came from another site is the ``Origin`` header the
browser adds (and cannot be made to forge). A page reached through a DNS name that an attacker
points at 127.0.0.1 (DNS rebinding) is same-origin to itself, so the ``Host`` header is checked
too. The rules, applied to every request (page, static files, health and the WebSocket handshake):

- ``Host`` must name one of the allowed host names, any port: the loopback names (``localhost``,
  ``127.0.0.1``, ``::1``), the address the server listens on, the names given with
  ``--public-name`` and, for a server listening on every address (``0.0.0.0``, ``::``), this
  machine's host name and the numeric address the request itself reached (the socket's own
  address: an IP literal, which no DNS name of an attacker can stand for);
- ``Origin``, when present, must be ``http://<allowed host>:<the Host header's port>`` (the page's
  own origin) or one of the origins given with ``--allow-origin``; ``Origin: null`` (sandboxed
  frames, ``file:`` pages) is refused. A request without ``Origin`` is not from a web page's
  script (browsers always send it on a WebSocket handshake), so tools and tests connect as before.

A refused request gets ``403`` with the reason, before any WebSocket is opened.
"""

from __future__ import annotations

from collections.abc import Iterable
from urllib.parse import urlsplit

LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")

#: Headers added to every response: the page runs only its own script and style, talks only to its
#: own server, may not be framed by another site, and files are never sniffed as another type.
SECURITY_HEADERS = {
    "Content-Security-Policy": (
        "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self'; "
        "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
    ),
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
    "Cross-Origin-Resource-Policy": "same-origin",
}


def normalise_origin(text: str) -> str:
    """``scheme://host[:port]`` in lower case, the form a browser sends, from a user's ``--allow-origin``.

    Raises:
      ValueError: for anything but an http(s) origin without path, query or credentials.
    """
    parts = urlsplit(text.strip())
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise ValueError(f"--allow-origin {text!r}: expected an origin such as http://host:port")
    if parts.path not in ("", "/") or parts.query or parts.fragment or parts.username or parts.password:
        raise ValueError(f"--allow-origin {text!r}: expected only scheme://host[:port], no path or credentials")
    host = parts.hostname
    host = f"[{host}]" if ":" in host else host
    try:
        port = parts.port
    except ValueError:
        raise ValueError(f"--allow-origin {text!r}: the port is not a number in 0-65535") from None
    default = {"http": 80, "https": 443}[parts.scheme]
    return f"{parts.scheme}://{host}" + ("" if port in (None, default) else f":{port}")


#: Listen addresses that mean every address of this machine.
WILDCARD_HOSTS = ("0.0.0.0", "::", "")


def _plain_address(address: str) -> str:
    """A numeric address as a ``Host`` header names it: lower case, no brackets, no IPv6 zone,
    an IPv4-mapped IPv6 address as its IPv4 form."""
    address = address.strip("[]").lower().split("%")[0]
    return address[7:] if address.startswith("::ffff:") and "." in address else address


def check_public_name(name: str) -> str:
    """A ``--public-name`` (a host name or address others reach this machine by), lower case.

    Raises:
      ValueError: for anything but a host name or a numeric address (no scheme, port or path).
    """
    import re

    text = name.strip().strip("[]").lower()
    if not text or len(text) > 253 or not re.fullmatch(r"[a-z0-9.:-]+", text) or text.startswith(("-", ".")):
        raise ValueError(f"--public-name {name!r}: expected a host name or address, e.g. robot-lab.local or 192.0.2.7")
    return text


def machine_addresses() -> list[str]:
    """This machine's IPv4 addresses beyond loopback, read from its interfaces (Linux) or its host
    name; nothing is sent anywhere. Empty when none is found."""
    import socket

    found: list[str] = []
    try:
        import fcntl
        import struct

        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for _, interface in socket.if_nameindex():
                request = struct.pack("256s", interface.encode()[:15])
                try:
                    packed = fcntl.ioctl(s.fileno(), 0x8915, request)  # SIOCGIFADDR: the interface's address
                except OSError:
                    continue
                found.append(socket.inet_ntoa(packed[20:24]))
    except (ImportError, OSError, AttributeError):
        pass
    try:
        found += [info[4][0] for info in socket.getaddrinfo(socket.gethostname(), None, socket.AF_INET)]
    except OSError:
        pass
    return sorted({a for a in found if not a.startswith("127.")})


def _split_host(host_header: str) -> tuple[str, str | None]:
    """``(host name, port or None)`` of a ``Host`` header, the name lower case and without brackets."""
    parts = urlsplit("//" + host_header.strip())
    try:
        port = parts.port
    except ValueError:
        port = -1
    return (parts.hostname or "").lower(), (None if port is None else str(port))


class OriginPolicy:
    """The allowed host names and extra origins of one server (see the module docstring).

    Args:
      listen_host: the address the server is bound to (allowed as a ``Host`` name besides loopback).
      allow_origins: extra origins (``scheme://host[:port]``) whose pages may connect.
    """

    def __init__(
        self, listen_host: str = "127.0.0.1", allow_origins: Iterable[str] = (), public_names: Iterable[str] = ()
    ):
        import socket

        names = {*LOOPBACK_NAMES}
        self.wildcard = listen_host in WILDCARD_HOSTS
        if listen_host and not self.wildcard:
            names.add(listen_host.strip("[]").lower())
        if self.wildcard:
            names.update(n.lower() for n in {socket.gethostname(), socket.getfqdn()} if n)
        for name in public_names:
            names.add(check_public_name(name))
        self.host_names = frozenset(names)
        self.extra_origins = frozenset(normalise_origin(o) for o in allow_origins)

    def refusal(self, host_header: str | None, origin: str | None, local_address: str | None = None) -> str | None:
        """Why a request with these headers is refused, or None when it is allowed.

        ``local_address``: the numeric address of this server that the request reached (the
        socket's own); on a server listening on every address, a ``Host`` naming it is allowed."""
        if not host_header:
            return "missing Host header"
        name, port = _split_host(host_header)
        own_address = self.wildcard and local_address is not None and name == _plain_address(local_address)
        if port == "-1" or not (name in self.host_names or own_address):
            allowed = sorted(self.host_names) + (["this server's own addresses"] if self.wildcard else [])
            return f"Host {host_header[:100]!r} is not this server (allowed: {allowed}; add names with --public-name)"
        if origin is None:
            return None
        own = "http://" + (f"[{name}]" if ":" in name else name) + ("" if port in (None, "80") else f":{port}")
        try:
            given = normalise_origin(origin)
        except ValueError:
            return f"Origin {origin[:100]!r} is not allowed (expected {own})"
        if given == own or given in self.extra_origins:
            return None
        return f"Origin {origin[:100]!r} is not allowed (expected {own}; add others with --allow-origin)"
