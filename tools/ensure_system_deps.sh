#!/usr/bin/env bash
# System packages a fresh Debian machine lacks; each is installed with apt-get only when
# missing (needs root), otherwise the script says exactly what to run. Idempotent and quiet.
# - libusb-1.0-0: Open3D's Linux wheels load libusb-1.0.so.0 (required: exit 1 without it);
# - chromium: the report test renders report.html in headless Chromium (tests/report/; only
#   the tests need it, so without root it is a warning, not a failure).
set -euo pipefail
if [ "$(uname -s)" != "Linux" ]; then exit 0; fi

can_apt() { command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = "0" ]; }

apt_install() {  # apt_install PACKAGE: install, updating the package lists once if needed
    echo "installing $1"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q "$1" >/dev/null 2>&1 || {
        apt-get update -q >/dev/null &&
            DEBIAN_FRONTEND=noninteractive apt-get install -y -q "$1" >/dev/null; }
}

status=0
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    if can_apt; then
        apt_install libusb-1.0-0
    else
        echo "open3d needs libusb-1.0.so.0: run 'sudo apt-get install libusb-1.0-0' (Debian/Ubuntu) and retry" >&2
        status=1
    fi
fi
if ! command -v chromium >/dev/null 2>&1; then
    if can_apt; then
        apt_install chromium
    else
        echo "warning: the report's browser test needs chromium: run 'sudo apt-get install chromium' (Debian)" >&2
    fi
fi
exit "$status"
