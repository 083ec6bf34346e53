"""The transport: a python-can Bus chosen by configuration.

Both processes open their bus through :func:`open_bus`, so moving the ECU from
``vcan0`` to a real ``can0`` or a USB adapter is a change of ``interface`` and
``channel`` in the scenario, not of code (python-can's ``can.Bus(interface=...,
channel=...)`` habit).  A missing SocketCAN device is reported in one line that
says how to create it; callers exit with status 2.
"""
from __future__ import annotations

from dataclasses import dataclass

import can

from btms_schema import spec

#: exit status of a node whose bus is missing
EXIT_NO_BUS = 2


class BusUnavailable(RuntimeError):
    """The configured CAN bus cannot be opened (message says how to fix it)."""


@dataclass(frozen=True)
class BusConfig:
    """``rig:`` section of a scenario: where the two processes meet, and how fast time runs."""

    interface: str = spec("socketcan", doc="any python-can interface: socketcan, virtual, pcan, kvaser, slcan, ...")
    channel: str = spec("vcan0", doc="bus channel, e.g. vcan0, can0")
    bitrate: int = spec(0, range=(0, 8_000_000), doc="bit rate for real hardware (0 = leave as configured)")
    realtime_factor: float = spec(1.0, range=(0.1, 1000.0),
                                  doc="plant/ECU clock speed-up, the same in both processes")
    command_timeout_cycles: float = spec(3.0, range=(1.0, 100.0),
                                         doc="a frame older than this many cycle times is invalid")
    bus_log: str = spec("bus.log", doc="bus recording in the run folder; the suffix picks the format: "
                                       ".log (candump), .asc, .blf, .trc, .mf4 (dbc.buslog)")

    def check(self) -> None:
        valid = getattr(can, "VALID_INTERFACES", None) or can.interfaces.VALID_INTERFACES
        if self.interface not in valid:
            raise ValueError(f"rig.interface {self.interface!r} is not a python-can interface "
                             f"(choose one of: {', '.join(sorted(valid))})")
        from .buslog import bus_log_problem

        problem = bus_log_problem(self.bus_log)
        if problem:
            raise ValueError(f"bus_log: {problem}")


def open_bus(cfg: BusConfig, **kwargs) -> can.BusABC:
    """Open the configured bus; raise BusUnavailable with a how-to line if it is missing."""
    extra = dict(kwargs)
    if cfg.bitrate:
        extra["bitrate"] = cfg.bitrate
    try:
        return can.Bus(interface=cfg.interface, channel=cfg.channel, **extra)
    except (OSError, can.CanError, ValueError) as exc:
        if cfg.interface == "socketcan":
            raise BusUnavailable(
                f"CAN bus {cfg.channel} is not available ({exc}); create it with "
                f"'sudo launch_scripts/setup-vcan.sh {cfg.channel}' (modprobe vcan; ip link add dev "
                f"{cfg.channel} type vcan; ip link set up {cfg.channel}), or on a kernel without vcan run "
                f"the rig inside the VM: launch_scripts/vcan-vm -- <command>") from None
        raise BusUnavailable(f"CAN bus {cfg.interface}:{cfg.channel} cannot be opened: {exc}") from None
