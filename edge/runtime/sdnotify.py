"""systemd's notify protocol (sd_notify(3)): READY=1, WATCHDOG=1, STATUS=... over $NOTIFY_SOCKET.

A datagram to the AF_UNIX socket systemd names in the environment; a no-op when not run by
systemd. `watchdog_interval()` is half of $WATCHDOG_USEC (the interval to ping at), or None.
"""

from __future__ import annotations

import os
import socket


class Notifier:
    """systemd's sd_notify over $NOTIFY_SOCKET (nothing outside systemd)."""

    def __init__(self):
        self.addr = os.environ.get("NOTIFY_SOCKET")
        self.sock = None
        if self.addr:
            if self.addr.startswith("@"):
                self.addr = "\0" + self.addr[1:]  # abstract namespace
            self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sent: list[str] = []

    def notify(self, state: str) -> None:
        """Send `state` (READY=1, WATCHDOG=1, STATUS=...) and remember it."""
        self.sent.append(state)
        if self.sock is not None:
            try:
                self.sock.sendto(state.encode(), self.addr)
            except OSError:
                pass  # systemd gone: nothing to tell

    @staticmethod
    def watchdog_interval() -> float | None:
        """Half of $WATCHDOG_USEC in seconds: how often to ping, or None."""
        usec = os.environ.get("WATCHDOG_USEC")
        try:
            return int(usec) / 2e6 if usec else None
        except ValueError:
            return None
