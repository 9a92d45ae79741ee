#!/usr/bin/env bash
# Open3D's Linux wheels load libusb-1.0.so.0, which a fresh Debian machine lacks.
# Install it when missing (needs root and apt-get); otherwise say exactly what to run.
set -euo pipefail
if [ "$(uname -s)" != "Linux" ]; then exit 0; fi
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then exit 0; fi
if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = "0" ]; then
    echo "installing libusb-1.0-0 (needed by open3d)"
    apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || {
        apt-get update -q >/dev/null && apt-get install -y -q libusb-1.0-0 >/dev/null; }
    exit 0
fi
echo "open3d needs libusb-1.0.so.0: run 'sudo apt-get install libusb-1.0-0' (Debian/Ubuntu) and retry" >&2
exit 1
