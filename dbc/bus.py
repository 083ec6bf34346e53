"""The transport: a python-can Bus chosen by configuration.

Both processes open their bus through :func:`open_bus`, so moving the ECU from
``vcan0`` to a real ``can0`` or a USB adapter is a change of ``interface`` and
``channel`` in the scenario's ``rig:`` section (btms_schema.scenario.RigConfig), not of code
(python-can's ``can.Bus(interface=..., channel=...)`` habit).  A node opens its bus with
``open_bus(cfg, node="ECU")``: it then receives only the IDs the DBC addresses to it (kernel
filters on SocketCAN, a BPF socket filter on udp_multicast), through an enlarged socket
buffer, and :func:`rx_stats` says how many frames the kernel dropped.  A missing SocketCAN
device is reported in one line that says how to create it; callers exit with status 2.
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
#: the udp_multicast group of a rig inside a network namespace (--netns): python-can's DEFAULT_GROUP_IPv4
UDP_GROUP = "239.74.163.2"
#: receive buffer requested for a node's socket.  The kernel charges each queued CAN frame
#: its skb truesize (~0.5-1 kB, not 16 bytes), so Linux's default 208 kB holds only a few
#: hundred frames; 1 MiB holds >1000, i.e. >1 s of a 700 frames/s flood on the node's own IDs
NODE_RCVBUF_BYTES = 1 << 20          # the default of RigConfig.receive_buffer_bytes
# Linux socket options python's socket module may not name (include/uapi/asm-generic/socket.h)
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
SO_MEMINFO = getattr(socket, "SO_MEMINFO", 55)
_SK_MEMINFO_DROPS, _SK_MEMINFO_VARS = 8, 9     # include/uapi/linux/sock_diag.h


class BusUnavailable(RigError):
    """The configured CAN bus cannot be opened (message says how to fix it)."""


def can_filters_for(node: str, db=None) -> list[dict]:
    """python-can ``can_filters`` that pass exactly the standard IDs ``node`` is a receiver of
    in the DBC (``can_mask`` 0x7FF, ``extended`` False: 29-bit frames never match).  On
    socketcan python-can installs them in the kernel (CAN_RAW_FILTER), so foreign frames
    never reach the socket's receive queue; other interfaces filter in software in recv()."""
    from dbc.database import _specs_for, transport_frames  # the one place that reads the DBC
    _db, specs = _specs_for(db)
    msgs = [s.message for s in specs.values()] + list(transport_frames(_db).values())    # + UDS/XCP requests
    ids = sorted(m.frame_id for m in msgs if node in m.receivers)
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
                f"{cfg.channel} type vcan; ip link set up {cfg.channel}); without kernel CAN run btms hil "
                f"with --netns (two processes on udp_multicast) or --in-process (threads on python-can's "
                f"virtual bus), or the rig inside the VM: launch_scripts/vcan-vm -- <command>") from None
        raise BusUnavailable(f"CAN bus {cfg.interface}:{cfg.channel} cannot be opened: {exc}") from None
    if rcvbuf_bytes is not None:
        set_receive_buffer(bus, rcvbuf_bytes)
    if node is not None:
        attach_udp_filter(bus, extra["can_filters"])     # udp_multicast: the same IDs, in the kernel too
    return bus


def recv_queued(bus, max_frames: int) -> list[can.Message]:
    """The frames already queued on ``bus`` that its filters pass, oldest first, at most
    ``max_frames``, without waiting.  Not ``bus.recv(0)`` in a loop: where python-can filters in
    software (``virtual``; on ``udp_multicast`` what the BPF filter passes up) ``recv(0)`` returns
    None as soon as the frame at the head of the queue is filtered out, though others wait
    behind it -- a babbling node then starves a node that reads once per step of its own frames
    (the packaged babbling_node case at 1x: 97.9 s of safe fan).  Reads python-can's backend
    hook ``_recv_internal`` the way ``BusABC.recv`` does, at most ``4 * max_frames`` times (a
    flood of filtered frames is bounded too).  A bus with its own ``recv_queued``
    (dbc.buslog.LoggedBus, which logs what it returns) is asked for it."""
    if hasattr(type(bus), "recv_queued"):
        return bus.recv_queued(max_frames)
    out: list[can.Message] = []
    for _ in range(4 * max_frames):
        msg, filtered = bus._recv_internal(timeout=0.0)
        if msg is None:
            break
        if filtered or bus._matches_filters(msg):
            out.append(msg)
            if len(out) >= max_frames:
                break
    return out


# -- kernel filters for python-can's udp_multicast bus
#
# python-can filters udp_multicast frames in recv(), in Python: every process on the group wakes
# for every frame, its own included (on lo a sender always receives its own datagrams, whatever
# IP_MULTICAST_LOOP says).  A classic BPF socket filter (SO_ATTACH_FILTER) drops, in the kernel,
# the frames whose arbitration_id is not one the node receives -- the udp_multicast analogue of
# CAN_RAW_FILTER.  It reads python-can 4.x's msgpack layout (can.interfaces.udp_multicast.utils.
# pack_message: a map of 11 entries, "timestamp" as a float64 first, then "arbitration_id");
# a datagram of any other shape is passed up (python-can's own filter still applies), so the
# kernel filter can only drop what recv() would have dropped.
SO_ATTACH_FILTER = getattr(socket, "SO_ATTACH_FILTER", 26)
_UDP_HEADER = 8                       # a UDP socket's filter sees the UDP header before the payload
_BPF_LD_B, _BPF_LD_H, _BPF_LD_W, _BPF_LD_LEN = 0x30, 0x28, 0x20, 0x80     # BPF_LD|size|BPF_ABS, BPF_LEN
_BPF_JEQ, _BPF_JGE, _BPF_JA, _BPF_RET = 0x15, 0x35, 0x05, 0x06
_ACCEPT, _DROP = 0xFFFFFFFF, 0
#: msgpack bytes the filter checks: fixmap(11), fixstr(9) "timestamp", float64, fixstr(14) "arbitration_id"
_MSGPACK_SIGNATURE = ((0, 0x8B), (1, 0xA9), (11, 0xCB), (20, 0xAE))
_ID_TYPE_AT, _ID_AT = 35, 36          # the id's msgpack type byte, then its value (uint8/16/32)


def udp_filter_program(ids) -> list[tuple[int, int, int, int]]:
    """Classic BPF (code, jt, jf, k) that accepts a python-can udp_multicast datagram whose
    arbitration_id is in ``ids`` or whose layout it does not know, and drops the others."""
    ids = sorted(set(int(i) for i in ids))
    u = _UDP_HEADER
    prog: list = [(_BPF_LD_LEN, 0, 0, 0), (_BPF_JGE, 0, "accept", u + _ID_AT + 4)]     # too short: pass up
    for off, byte in _MSGPACK_SIGNATURE:
        prog += [(_BPF_LD_B, 0, 0, u + off), (_BPF_JEQ, 0, "accept", byte)]
    # the id: positive fixint (the type byte is the value), uint8 (0xcc), uint16 (0xcd), uint32 (0xce)
    prog += [(_BPF_LD_B, 0, 0, u + _ID_TYPE_AT), (_BPF_JGE, 0, "compare", 0x80),
             (_BPF_JEQ, 0, "u16", 0xCC), (_BPF_LD_B, 0, 0, u + _ID_AT), (_BPF_JA, 0, 0, "compare"),
             "u16", (_BPF_JEQ, 0, "u32", 0xCD), (_BPF_LD_H, 0, 0, u + _ID_AT), (_BPF_JA, 0, 0, "compare"),
             "u32", (_BPF_JEQ, 0, "accept", 0xCE), (_BPF_LD_W, 0, 0, u + _ID_AT),
             "compare", *[(_BPF_JEQ, "accept", 0, i) for i in ids], (_BPF_RET, 0, 0, _DROP),
             "accept", (_BPF_RET, 0, 0, _ACCEPT)]
    labels, code = {}, []
    for ins in prog:                        # a string is a label: the position of the next instruction
        if isinstance(ins, str):
            labels[ins] = len(code)
        else:
            code.append(ins)

    def rel(x, pc):                         # jumps are forward, relative to the next instruction
        return labels[x] - pc - 1 if isinstance(x, str) else x

    out = []
    for pc, (op, jt, jf, k) in enumerate(code):
        out.append((op, 0, 0, rel(k, pc)) if op == _BPF_JA else (op, rel(jt, pc), rel(jf, pc), k))
    assert all(0 <= jt <= 255 and 0 <= jf <= 255 for _, jt, jf, _ in out)
    return out


def _udp_socket(bus: can.BusABC) -> socket.socket | None:
    """The UDP socket of a python-can udp_multicast bus, else None."""
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    return sock if isinstance(sock, socket.socket) and sock.type == socket.SOCK_DGRAM else None


def attach_udp_filter(bus: can.BusABC, can_filters) -> bool:
    """Install :func:`udp_filter_program` for ``can_filters`` (exact standard-ID matches, the
    shape :func:`can_filters_for` returns) on a udp_multicast bus; False (python-can filters in
    recv() alone) on other interfaces, other filter shapes or a kernel that refuses it."""
    import ctypes

    sock = _udp_socket(bus)
    if sock is None or not can_filters or any(f.get("can_mask") != STANDARD_ID_MASK or f.get("extended") is not False
                                              or not 0 <= f["can_id"] <= STANDARD_ID_MASK for f in can_filters):
        return False
    prog = udp_filter_program(f["can_id"] for f in can_filters)
    code = ctypes.create_string_buffer(b"".join(struct.pack("HBBI", *ins) for ins in prog))
    try:   # struct sock_fprog {unsigned short len; struct sock_filter *filter;}: the kernel copies the code
        sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, struct.pack("HP", len(prog), ctypes.addressof(code)))
    except OSError:
        return False
    bus._btms_kernel_filter = True
    return True


def _raw_socket(bus: can.BusABC) -> socket.socket | None:
    """The SocketCAN raw socket of a python-can socketcan bus, else None."""
    sock = getattr(bus, "socket", None)
    return sock if isinstance(sock, socket.socket) and sock.family == getattr(socket, "AF_CAN", -1) else None


def set_receive_buffer(bus: can.BusABC, nbytes: int) -> int | None:
    """Ask for an ``nbytes`` receive buffer on a socketcan bus; returns what the kernel granted
    (getsockopt, i.e. doubled for its bookkeeping), None on other interfaces.  SO_RCVBUFFORCE
    (root/CAP_NET_ADMIN) may exceed net.core.rmem_max; without it the kernel caps the request
    silently at rmem_max, which the returned value shows."""
    sock = _raw_socket(bus) or _udp_socket(bus)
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
    udp = _udp_socket(bus)
    if udp is not None:        # udp_multicast: the BPF pre-filter and the buffer; no drop count, because
        # a UDP socket's sk_drops also counts every datagram its filter rejected
        return RxStats(type(bus).__name__, bool(getattr(bus, "_btms_kernel_filter", False)),
                       udp.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF), None)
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
