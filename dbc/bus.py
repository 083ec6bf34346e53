"""The transport: a python-can Bus chosen by configuration.

Both processes open their bus through :func:`open_bus`, so moving the ECU from
``vcan0`` to a real ``can0`` or a USB adapter is a change of ``interface`` and
``channel`` in the scenario's ``rig:`` section (btms_schema.scenario.RigConfig), not of code
(python-can's ``can.Bus(interface=..., channel=...)`` habit).  A node opens its bus with
``open_bus(cfg, node="ECU")``: it then receives only the IDs the DBC addresses to it (kernel
filters on SocketCAN), through an enlarged socket buffer, and :func:`rx_stats` says how many
frames the kernel dropped.  A missing SocketCAN device is reported in one line that says how to
create it; callers exit with status 2.
"""
from __future__ import annotations

import socket
import struct
from dataclasses import dataclass

import can

from btms_schema.errors import ConfigError, ContractError, RigError
from btms_schema.scenario import RigConfig

#: exit status of a node whose bus is missing
EXIT_NO_BUS = 2
#: exact match of an 11-bit identifier
STANDARD_ID_MASK = 0x7FF
#: receive buffer requested for a node's socket.  The kernel charges each queued CAN frame
#: its skb truesize (~0.5-1 kB, not 16 bytes), so Linux's default 208 kB holds only a few
#: hundred frames; 1 MiB holds >1000, i.e. >1 s of a 700 frames/s flood on the node's own IDs
NODE_RCVBUF_BYTES = 1 << 20          # the default of BusConfig.receive_buffer_bytes
# Linux socket options python's socket module may not name (include/uapi/asm-generic/socket.h)
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
SO_MEMINFO = getattr(socket, "SO_MEMINFO", 55)
_SK_MEMINFO_DROPS, _SK_MEMINFO_VARS = 8, 9     # include/uapi/linux/sock_diag.h

BusConfig = RigConfig          # the name the nodes used before the schema had one home


class BusUnavailable(RigError):
    """The configured CAN bus cannot be opened (message says how to fix it)."""


def can_filters_for(node: str, db=None) -> list[dict]:
    """python-can ``can_filters`` that pass exactly the standard IDs ``node`` is a receiver of
    in the DBC (``can_mask`` 0x7FF, ``extended`` False: 29-bit frames never match).  On
    socketcan python-can installs them in the kernel (CAN_RAW_FILTER), so foreign frames
    never reach the socket's receive queue; other interfaces filter in software in recv()."""
    from dbc.codec import _specs_for  # the one place that reads the DBC
    _db, specs = _specs_for(db)
    ids = sorted(s.message.frame_id for s in specs.values() if node in s.message.receivers)
    if not ids:
        nodes = sorted({n for s in specs.values() for n in s.message.receivers})
        raise ContractError(f"node {node!r} receives no message in the DBC (allowed: {', '.join(nodes)})")
    return [{"can_id": i, "can_mask": STANDARD_ID_MASK, "extended": False} for i in ids]


def open_bus(cfg: RigConfig, *, node: str | None = None, db=None, rcvbuf_bytes: int | None = None,
             **kwargs) -> can.BusABC:
    """Open the configured bus; raise BusUnavailable with a how-to line if it is missing.

    ``node`` (PLANT, ECU) makes it that node's receive path: only the IDs it receives in the
    DBC pass (:func:`can_filters_for`; in the kernel on socketcan), and on socketcan the
    socket's receive buffer is enlarged to ``rcvbuf_bytes`` (default ``cfg.receive_buffer_bytes``)
    so that a burst of its own IDs is queued, not dropped.  Without ``node`` every frame
    passes (taps, loggers, gateways).  :func:`rx_stats` reads what the kernel dropped."""
    extra = dict(kwargs)
    if cfg.bitrate:
        extra["bitrate"] = cfg.bitrate
    if node is not None:
        if "can_filters" in extra:
            raise ConfigError("open_bus: pass either node= (filters from the DBC) or can_filters=, not both")
        extra["can_filters"] = can_filters_for(node, db)
        if rcvbuf_bytes is None:
            rcvbuf_bytes = cfg.receive_buffer_bytes
    try:
        bus = can.Bus(interface=cfg.interface, channel=cfg.channel, **extra)
    except (OSError, can.CanError, ValueError) as exc:
        if cfg.interface == "socketcan":
            raise BusUnavailable(
                f"CAN bus {cfg.channel} is not available ({exc}); create it with "
                f"'sudo launch_scripts/setup-vcan.sh {cfg.channel}' (modprobe vcan; ip link add dev "
                f"{cfg.channel} type vcan; ip link set up {cfg.channel}), or on a kernel without vcan run "
                f"the rig inside the VM: launch_scripts/vcan-vm -- <command>") from None
        raise BusUnavailable(f"CAN bus {cfg.interface}:{cfg.channel} cannot be opened: {exc}") from None
    if rcvbuf_bytes is not None:
        set_receive_buffer(bus, rcvbuf_bytes)
    return bus


def _raw_socket(bus: can.BusABC) -> socket.socket | None:
    """The SocketCAN raw socket of a python-can socketcan bus, else None."""
    sock = getattr(bus, "socket", None)
    return sock if isinstance(sock, socket.socket) and sock.family == getattr(socket, "AF_CAN", -1) else None


def set_receive_buffer(bus: can.BusABC, nbytes: int) -> int | None:
    """Ask for an ``nbytes`` receive buffer on a socketcan bus; returns what the kernel granted
    (getsockopt, i.e. doubled for its bookkeeping), None on other interfaces.  SO_RCVBUFFORCE
    (root/CAP_NET_ADMIN) may exceed net.core.rmem_max; without it the kernel caps the request
    silently at rmem_max, which the returned value shows."""
    sock = _raw_socket(bus)
    if sock is None:
        return None
    if not 1024 <= nbytes <= 1 << 30:
        raise ConfigError(f"rcvbuf_bytes = {nbytes}: allowed 1024 .. {1 << 30}")
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, nbytes)
    except PermissionError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, nbytes)
    return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)


@dataclass(frozen=True)
class RxStats:
    """The receive path of one bus, as far as the OS tells."""

    interface: str
    kernel_filter: bool               # filters applied in the kernel (socketcan), not in recv()
    rcvbuf_bytes: int | None          # granted receive buffer (socketcan), else None
    dropped: int | None               # frames the kernel dropped on a full receive queue, else None

    def as_dict(self) -> dict:
        return {"interface": self.interface, "kernel_filter": self.kernel_filter,
                "rcvbuf_bytes": self.rcvbuf_bytes, "dropped": self.dropped}


def rx_stats(bus: can.BusABC) -> RxStats:
    """Receive-queue overflow counter and settings of a bus.

    On socketcan ``dropped`` is the socket's sk_drops, the counter that SO_RXQ_OVFL would
    attach to each received frame as ancillary data.  python-can 4.6 cannot deliver that
    ancillary data (``capture_message`` reserves room for the timestamp only and asserts a
    single control message), so the same kernel counter is read with
    getsockopt(SO_MEMINFO)[SK_MEMINFO_DROPS] (Linux >= 4.6) whenever asked.  Other
    interfaces expose no drop counter (``None``): python-can's virtual bus has an unbounded
    queue and drops nothing."""
    bus = getattr(bus, "wrapped", bus)          # a dbc.buslog.LoggedBus: the bus it logs
    sock = _raw_socket(bus)
    # python-can marks a socketcan bus _is_filtered even for "no filters" (it installs a
    # match-all filter then): the kernel filters only when filters were given
    kernel = bool(getattr(bus, "filters", None)) and bool(getattr(bus, "_is_filtered", False)) and sock is not None
    if sock is None:
        return RxStats(type(bus).__name__, False, None, None)
    return RxStats("socketcan", kernel, sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF),
                   socket_drops(sock))


def socket_drops(sock: socket.socket) -> int | None:
    """Frames (datagrams) the kernel dropped because ``sock``'s receive queue was full
    (sk_drops via SO_MEMINFO); None where the kernel does not report it."""
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, 4 * _SK_MEMINFO_VARS)
    except OSError:                       # kernel before 4.6: no counter to read
        return None
    n = len(raw) // 4
    return struct.unpack(f"={n}I", raw[:4 * n])[_SK_MEMINFO_DROPS] if n > _SK_MEMINFO_DROPS else None
