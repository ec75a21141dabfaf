"""The HIL's CAN bus: `virtual:NAME` opens `InProcessBus`, anything else goes to edge.runtime.canbus.open_bus.

`InProcessBus` is python-can's virtual bus (same channels and semantics: a bus opened with
python-can's own `virtual` interface on the same channel, as the edge daemon does, hears it and is
heard) except that each receiver's copy of a frame is built field by field instead of by
`copy.deepcopy`, about a tenth of the cost, and that its own receive queue is a
`queue.SimpleQueue` (C, no condition variable; the same put/get calls, unbounded like
python-can's default) instead of a `queue.Queue`, read without python-can's per-frame log call and
filter loop when no filters are set; the lock-step HIL moves some 1,200 frames per
simulated second through it. It lives in hil/, not edge/: like python-can's virtual bus it stamps
received frames with the wall clock, which the car's code never reads.
"""

from __future__ import annotations

import queue
import time

import can
from can.interfaces.virtual import VirtualBus, channels_lock

from edge.can.codec import copy_message
from edge.runtime.canbus import open_bus as edge_open_bus


class InProcessBus(VirtualBus):
    """python-can's virtual bus with cheaper frame copies and a SimpleQueue receive queue (module docstring)."""

    def __init__(self, channel, **kw) -> None:
        super().__init__(channel=channel, **kw)
        if kw.get("rx_queue_size", 0):
            return  # a bounded queue: python-can's own
        with channels_lock:  # swap our receive queue, in the channel's list too; keep anything already sent
            fast = queue.SimpleQueue()
            while not self.queue.empty():
                fast.put(self.queue.get_nowait())
            self.channel[self.channel.index(self.queue)] = fast
            self.queue = fast

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._check_if_open()
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        all_sent = True
        for bus_queue in self.channel:
            if bus_queue is self.queue and not self.receive_own_messages:
                continue
            copy = copy_message(msg, timestamp, self.channel_id, bus_queue is not self.queue)
            try:
                bus_queue.put(copy, block=True, timeout=timeout)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")


    def recv(self, timeout: float | None = None) -> can.Message | None:
        """python-can's `recv` (None when nothing arrives within `timeout`; 0 polls, None waits)
        straight from the queue when no filters are set; with filters, python-can's own."""
        if self._filters is not None:
            return super().recv(timeout)
        self._check_if_open()
        try:
            if timeout is not None and timeout <= 0.0:
                return self.queue.get_nowait()
            return self.queue.get(block=True, timeout=timeout)
        except queue.Empty:
            return None


def open_bus(spec: str | None = None, **kw) -> can.BusABC:
    """`virtual:NAME` as an InProcessBus; anything else as the car opens it."""
    if spec and spec.partition(":")[0] == "virtual":
        return InProcessBus(channel=spec.partition(":")[2] or "coneracer", receive_own_messages=False)
    return edge_open_bus(spec, **kw)
