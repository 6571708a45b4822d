#!/usr/bin/env bash
# Install the eha-hil gateway as a systemd service on the drive PC: the user, the venv, the
# configuration and the unit. Run as root from a source tree; run it again at will (an update
# reinstalls the package and the unit, and keeps the configuration an operator has edited).
#
#   sudo tools/install-service.sh
#   sudoedit /etc/eha-hil/gateway.toml      # bus, axis, timing; check: eha-hil check-config FILE
#   sudo systemctl enable --now eha-hil     # starting the gateway arms the axis: your decision
#
# Overrides (environment): PREFIX (/opt/eha-hil), CONFIG_DIR (/etc/eha-hil),
# UNIT_DIR (/etc/systemd/system), UDEV_DIR (/etc/udev/rules.d), SERVICE_USER (eha-hil),
# PYTHON (the distribution's /usr/bin/python3 where it is 3.11 or later and has venv, else
# python3 on the PATH).
set -euo pipefail

say() { printf 'install-service: %s\n' "$*"; }

SRC=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
PREFIX=${PREFIX:-/opt/eha-hil}
CONFIG_DIR=${CONFIG_DIR:-/etc/eha-hil}
UNIT_DIR=${UNIT_DIR:-/etc/systemd/system}
UDEV_DIR=${UDEV_DIR:-/etc/udev/rules.d}
SERVICE_USER=${SERVICE_USER:-eha-hil}
# The distribution's interpreter by default, where it is 3.11 or later and can make a venv:
# Debian's and Ubuntu's python3 are built with PGO and LTO, a default pyenv build (which may be
# the first python3 on root's PATH) with neither (docs/performance.md).
if [ -z "${PYTHON:-}" ]; then
    PYTHON=python3
    if [ -x /usr/bin/python3 ]; then
        if /usr/bin/python3 -c 'import sys, ensurepip; sys.exit(sys.version_info < (3, 11))' \
                2>/dev/null; then
            PYTHON=/usr/bin/python3
        else
            say "not /usr/bin/python3 ($(/usr/bin/python3 -V 2>&1); 3.11 or later and its venv" \
                "module needed: apt install python3-venv): python3 from the PATH"
        fi
    fi
fi
CONFIG=$CONFIG_DIR/gateway.toml
UNIT=$UNIT_DIR/eha-hil.service
RULE=$UDEV_DIR/60-eha-hil-cpu-latency.rules
LATENCY_DEVICE=/dev/cpu_dma_latency

# 1. An unprivileged system user and group of its own: raw CAN sockets need no capability.
if getent passwd "$SERVICE_USER" >/dev/null; then
    say "user $SERVICE_USER exists"
else
    useradd --system --user-group --no-create-home --home-dir /nonexistent \
        --shell /usr/sbin/nologin "$SERVICE_USER"
    say "created user $SERVICE_USER"
fi

# 2. The venv, and the package (re)installed into it.
if [ ! -x "$PREFIX/bin/python" ]; then
    "$PYTHON" -m venv "$PREFIX"
    say "created venv $PREFIX with $("$PYTHON" -c 'import os, sys; print(os.path.realpath(sys.executable), sys.version.split()[0])')"
fi
"$PREFIX/bin/pip" install --quiet --disable-pip-version-check "$SRC"
say "installed $("$PREFIX/bin/pip" show eha-hil 2>/dev/null | sed -n 's/^Version: /eha-hil /p') into $PREFIX"

# 3. The service's group may hold a CPU latency request ([timing] cpu_latency_us): a udev rule
#    for the device, applied now as well where this is the system's udev.
install -d -m 0755 "$UDEV_DIR"
tmp=$(mktemp)
sed "s#GROUP=\"eha-hil\"#GROUP=\"$SERVICE_USER\"#" "$SRC/tools/systemd/60-eha-hil-cpu-latency.rules" >"$tmp"
install -m 0644 "$tmp" "$RULE"
rm -f "$tmp"
say "installed $RULE"
if [ "$UDEV_DIR" = /etc/udev/rules.d ] && [ -c "$LATENCY_DEVICE" ]; then
    if command -v udevadm >/dev/null && [ -d /run/udev ]; then
        udevadm control --reload
        udevadm trigger --settle --subsystem-match=misc --sysname-match=cpu_dma_latency
    fi
    if [ "$(stat -c %G "$LATENCY_DEVICE")" != "$SERVICE_USER" ]; then
        # no udev running (a container): until the next boot, by hand
        chgrp "$SERVICE_USER" "$LATENCY_DEVICE" && chmod 0660 "$LATENCY_DEVICE"
    fi
    say "$LATENCY_DEVICE: $(stat -c '%U:%G %a' "$LATENCY_DEVICE")"
fi

# 4. The configuration: the documented defaults with real time required, never overwritten.
if [ -e "$CONFIG" ]; then
    say "kept $CONFIG"
else
    install -d -m 0755 "$CONFIG_DIR"
    tmp=$(mktemp)
    sed 's/^realtime = "off"/realtime = "required"/' "$SRC/tools/gateway.toml" >"$tmp"
    install -m 0644 "$tmp" "$CONFIG"
    rm -f "$tmp"
    say "wrote $CONFIG (edit bus, axis, timing)"
fi
"$PREFIX/bin/eha-hil" check-config "$CONFIG" ||
    say "WARNING: $CONFIG has problems (above); the service refuses to start until fixed"

# 5. The unit, pointing at this prefix and configuration.
install -d -m 0755 "$UNIT_DIR"
tmp=$(mktemp)
sed -e "s#/opt/eha-hil/bin/eha-hil#$PREFIX/bin/eha-hil#g" -e "s#/etc/eha-hil/gateway.toml#$CONFIG#g" \
    -e "s#^User=eha-hil#User=$SERVICE_USER#" -e "s#^Group=eha-hil#Group=$SERVICE_USER#" \
    "$SRC/tools/systemd/eha-hil.service" >"$tmp"
install -m 0644 "$tmp" "$UNIT"
rm -f "$tmp"
say "installed $UNIT"

if [ -d /run/systemd/system ] && [ "$UNIT_DIR" = /etc/systemd/system ]; then
    systemctl daemon-reload
    say "systemd reloaded; start with: systemctl enable --now eha-hil"
else
    say "systemd is not running here: the unit is installed, not loaded"
fi
