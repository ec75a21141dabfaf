"""Opening the CAN bus through python-can: a `kind:channel` spec, or python-can's own configuration.

`virtual:NAME` (in one process, for tests and the demo), `socketcan:vcan0` / `socketcan:can0`
(Linux), or any python-can interface by its settings (interface, channel, bitrate); with neither
given, python-can reads `~/.canrc` / `$CAN_INTERFACE` as usual.
"""

from __future__ import annotations

import socket

import can

from edge.errors import ConeracerError

VCAN_HELP = "create it with: modprobe vcan; ip link add dev vcan0 type vcan; ip link set up vcan0"


def open_bus(spec: str | None = None, *, interface: str | None = None, channel: str | None = None,
             bitrate: int | None = None) -> can.BusABC:
    """A python-can bus from `virtual:NAME` / `socketcan:CHANNEL` or interface and channel (else ~/.canrc)."""
    if spec:
        kind, _, chan = spec.partition(":")
        interface, channel = kind, chan or channel
    if interface == "virtual":
        return can.Bus(interface="virtual", channel=channel or "coneracer", receive_own_messages=False)
    if interface == "socketcan":
        if not hasattr(socket, "AF_CAN"):
            raise ConeracerError("socketcan is not available on this system (no AF_CAN): use --can virtual:NAME")
        try:
            return can.Bus(interface="socketcan", channel=channel or "vcan0")
        except (OSError, can.CanError) as e:
            raise ConeracerError(f"cannot open socketcan channel {channel or 'vcan0'!r} ({e}); {VCAN_HELP}") from None
    if spec and interface not in can.VALID_INTERFACES:
        raise ConeracerError(f"unknown CAN spec {spec!r}: use virtual:NAME or socketcan:CHANNEL")
    kw = {k: v for k, v in (("interface", interface), ("channel", channel), ("bitrate", bitrate)) if v is not None}
    try:
        return can.Bus(**kw)
    except (OSError, can.CanError, ValueError, ImportError) as e:
        raise ConeracerError(f"cannot open CAN bus {kw or '(from ~/.canrc)'}: {e}") from None
