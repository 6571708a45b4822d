#!/usr/bin/env bash
# Bring up a CAN interface for eha-hil on a real Linux box (root, or CAP_NET_ADMIN).
#
#   tools/vcan-setup.sh                 # virtual CAN vcan0 (the simulated drive and the gateway)
#   tools/vcan-setup.sh vcan1
#   tools/vcan-setup.sh can0 1000000    # a real controller at 1 Mbit/s, automatic bus-off restart
#
# Then, for example:
#   eha-hil sim --interface socketcan --channel vcan0 &
#   eha-hil run --interface socketcan --channel vcan0 --duration 10
#   candump -L vcan0        # (can-utils) or: eha-hil run ... --log run.log
set -euo pipefail
iface=${1:-vcan0}
bitrate=${2:-1000000}

if [[ $iface == vcan* ]]; then
    modprobe vcan
    ip link show "$iface" >/dev/null 2>&1 || ip link add dev "$iface" type vcan
    ip link set "$iface" mtu 16            # classic CAN frames only
else
    ip link set "$iface" down 2>/dev/null || true
    # restart-ms: leave bus-off by itself after 100 ms; the gateway reports BUS_ERROR meanwhile
    ip link set "$iface" type can bitrate "$bitrate" restart-ms 100
fi
# A short transmit queue: a full queue must fail a send (ENOBUFS, counted by the gateway)
# rather than hold stale commands for replay.
ip link set "$iface" txqueuelen 16
ip link set "$iface" up
ip -details link show "$iface"
