#!/bin/sh
# can-up.sh - bring a CAN interface up without systemd-networkd (needs root / CAP_NET_ADMIN).
#
#   can-up.sh vcan0                     create the virtual interface if missing, set it up
#   can-up.sh can0 [BITRATE] [RESTART_MS] [SAMPLE_POINT]
#                                       configure a real controller and set it up
#                                       (defaults: 500000 bit/s, 100 ms, 0.875)
#
# RESTART_MS is the automatic restart delay after bus-off (0 would leave the controller off
# the bus until someone restarts it). Idempotent: running it again reapplies the settings.
set -eu

iface=${1:?usage: can-up.sh IFACE [BITRATE] [RESTART_MS] [SAMPLE_POINT]}
bitrate=${2:-500000}
restart_ms=${3:-100}
sample_point=${4:-0.875}
PATH="$PATH:/usr/sbin:/sbin"

case "$iface" in
vcan*)
    if ! ip link show dev "$iface" >/dev/null 2>&1; then
        modprobe vcan 2>/dev/null || true
        ip link add dev "$iface" type vcan
    fi
    ip link set dev "$iface" up
    ;;
*)
    if ! ip link show dev "$iface" >/dev/null 2>&1; then
        echo "can-up.sh: no interface $iface (driver not loaded? see dmesg)" >&2
        exit 1
    fi
    # The bit timing can only change while the interface is down.
    ip link set dev "$iface" down
    ip link set dev "$iface" type can bitrate "$bitrate" sample-point "$sample_point" \
        restart-ms "$restart_ms"
    ip link set dev "$iface" up
    ;;
esac
ip -details link show dev "$iface"
