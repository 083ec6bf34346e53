"""The transport: a python-can Bus chosen by configuration.

Both processes open their bus through :func:`open_bus`, so moving the ECU from
``vcan0`` to a real ``can0`` or a USB adapter is a change of ``interface`` and
``channel`` in the scenario's ``rig:`` section (btms_schema.scenario.RigConfig), not of
code (python-can's ``can.Bus(interface=..., channel=...)`` habit).  A missing SocketCAN
device is reported in one line that says how to create it; callers exit with status 2.
"""
from __future__ import annotations

import can

from btms_schema.errors import RigError
from btms_schema.scenario import RigConfig

#: exit status of a node whose bus is missing
EXIT_NO_BUS = 2

BusConfig = RigConfig          # the name the nodes used before the schema had one home


class BusUnavailable(RigError):
    """The configured CAN bus cannot be opened (message says how to fix it)."""


def open_bus(cfg: RigConfig, **kwargs) -> can.BusABC:
    """Open the configured bus; raise BusUnavailable with a how-to line if it is missing."""
    extra = dict(kwargs)
    if cfg.bitrate:
        extra["bitrate"] = cfg.bitrate
    try:
        return can.Bus(interface=cfg.interface, channel=cfg.channel, **extra)
    except (OSError, can.CanError, ValueError) as exc:   # python-can raises these for a missing device
        if cfg.interface == "socketcan":
            raise BusUnavailable(
                f"CAN bus {cfg.channel} is not available ({exc}); create it with "
                f"'sudo launch_scripts/setup-vcan.sh {cfg.channel}' (modprobe vcan; ip link add dev "
                f"{cfg.channel} type vcan; ip link set up {cfg.channel}), or on a kernel without vcan run "
                f"the rig inside the VM: launch_scripts/vcan-vm -- <command>") from None
        raise BusUnavailable(f"CAN bus {cfg.interface}:{cfg.channel} cannot be opened: {exc}") from None
