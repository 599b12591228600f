"""The ``--scheduler`` address of a sweep, checked before any work is done.

A Dask scheduler address is ``tcp://HOST:PORT`` (``tls://`` also; a bare ``HOST:PORT``
means ``tcp://``). :func:`check_scheduler` parses it and opens one TCP connection to it
with a short timeout, so that a mistyped or unreachable address is a one-line
:class:`~formula_mpc.errors.InputError` and not a traceback after the sweep was planned.
"""

from __future__ import annotations

import re
import socket

from formula_mpc.errors import InputError

CONNECT_TIMEOUT_S = 5.0
"""How long the reachability probe waits for the scheduler to accept a connection [s]."""

_ADDRESS = re.compile(
    r"^(?:(?P<scheme>tcp|tls)://)?(?P<host>\[[0-9A-Fa-f:.]+\]|[^\s/:\[\]]+):(?P<port>\d{1,5})/?$"
)


def parse_scheduler(address: str) -> tuple[str, str, int]:
    """``(scheme, host, port)`` of a scheduler address.

    Raises:
        InputError: for anything but ``[tcp://|tls://]HOST:PORT`` with a port in 1-65535.
    """
    match = _ADDRESS.match(address.strip()) if isinstance(address, str) else None
    if match is None:
        raise InputError(
            f"--scheduler: {address!r} is not a Dask scheduler address; expected tcp://HOST:PORT"
        )
    port = int(match["port"])
    if not 1 <= port <= 65535:
        raise InputError(f"--scheduler: port {port} of {address!r} is not in 1-65535")
    return match["scheme"] or "tcp", match["host"].strip("[]"), port


def check_scheduler(address: str, timeout: float = CONNECT_TIMEOUT_S) -> str:
    """Parse ``address`` and check that something accepts connections there.

    Returns:
        The address as given (stripped).

    Raises:
        InputError: (one line) for a malformed address, an unknown host or a scheduler
            that does not accept a connection within ``timeout`` seconds.
    """
    _, host, port = parse_scheduler(address)
    try:
        with socket.create_connection((host, port), timeout=timeout):
            pass
    except socket.gaierror as exc:
        raise InputError(f"--scheduler: unknown host {host!r} ({exc.strerror or exc})") from None
    except OSError as exc:
        reason = "timed out" if isinstance(exc, TimeoutError) else (exc.strerror or str(exc))
        raise InputError(
            f"--scheduler: no Dask scheduler reachable at {address.strip()} ({reason})"
        ) from None
    return address.strip()
