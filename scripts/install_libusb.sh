#!/usr/bin/env bash
# Debian's libusb-1.0-0: the open3d-cpu wheel (the `real` extra, manyhands.real.perception) links
# libusb-1.0.so.0 and fails to import without it; pyrealsense2 needs it too.
# Idempotent: does nothing when the library is already there. Needs root (CI runs as root).
set -euo pipefail
if ldconfig -p 2>/dev/null | grep -q 'libusb-1\.0\.so\.0'; then
    echo "libusb-1.0: present"
    exit 0
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends libusb-1.0-0 >/dev/null
echo "libusb-1.0: installed"
