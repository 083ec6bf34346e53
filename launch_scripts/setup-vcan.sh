#!/usr/bin/env bash
# Create and bring up virtual SocketCAN devices (default: vcan0).
#   sudo launch_scripts/setup-vcan.sh [vcan0 [vcan1 ...]]
# On a kernel without the vcan module (e.g. some cloud or CI kernels) this fails with a
# hint: run the rig and its tests inside the throw-away VM instead (launch_scripts/vcan-vm).
set -euo pipefail
devs=("$@"); [ ${#devs[@]} -gt 0 ] || devs=(vcan0)
if ! modprobe vcan 2>/dev/null && [ ! -d /sys/module/vcan ]; then
    echo "setup-vcan: this kernel has no vcan module ($(uname -r))." >&2
    echo "  Install your distribution's full kernel modules (e.g. linux-modules-extra-\$(uname -r))," >&2
    echo "  or run inside the VM:  make vm-setup && launch_scripts/vcan-vm -- <command>" >&2
    exit 2
fi
for dev in "${devs[@]}"; do
    if ! ip link show "$dev" >/dev/null 2>&1; then
        ip link add dev "$dev" type vcan
    fi
    ip link set up "$dev"
    echo "setup-vcan: $dev is up"
done
