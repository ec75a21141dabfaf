"""Opening the CAN bus through python-can: a `kind:channel` spec, or python-can's own configuration.

`virtual:NAME` (in one process, for tests and the demo: python-can's virtual bus with a cheaper
per-receiver copy, `InProcessBus`), `socketcan:vcan0` / `socketcan:can0`
(Linux), or any python-can interface by its settings (interface, channel, bitrate); with neither
given, python-can reads `~/.canrc` / `$CAN_INTERFACE` as usual.
"""

from __future__ import annotations

import queue
import socket
import time

import can
from can.interfaces.virtual import VirtualBus

from edge.errors import ConeracerError

VCAN_HELP = "create it with: modprobe vcan; ip link add dev vcan0 type vcan; ip link set up vcan0"


class InProcessBus(VirtualBus):
    """python-can's virtual bus (same channels, queues and semantics: a bus opened with python-can's
    own `virtual` interface on the same channel hears it and is heard), except that each receiver's
    copy of a frame is built field by field instead of by `copy.deepcopy`, about a tenth of the
    cost; the lock-step HIL moves some 1,200 frames per simulated second through it."""

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._check_if_open()
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        all_sent = True
        for bus_queue in self.channel:
            if bus_queue is self.queue and not self.receive_own_messages:
                continue
            copy = can.Message(timestamp=timestamp, arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                               is_remote_frame=msg.is_remote_frame, is_error_frame=msg.is_error_frame,
                               channel=self.channel_id, dlc=msg.dlc, data=bytearray(msg.data), is_fd=msg.is_fd,
                               is_rx=bus_queue is not self.queue, bitrate_switch=msg.bitrate_switch,
                               error_state_indicator=msg.error_state_indicator)
            try:
                bus_queue.put(copy, block=True, timeout=timeout)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")


def open_bus(spec: str | None = None, *, interface: str | None = None, channel: str | None = None,
             bitrate: int | None = None) -> can.BusABC:
    if spec:
        kind, _, chan = spec.partition(":")
        interface, channel = kind, chan or channel
    if interface == "virtual":
        return InProcessBus(channel=channel or "coneracer", receive_own_messages=False)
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
