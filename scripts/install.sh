#!/usr/bin/env bash
# Install the engine on Debian with Python 3.11: the system libraries first, then the package.
#   bash scripts/install.sh
# Open3D (open3d-cpu) loads libusb-1.0 at import time; Debian's libusb-1.0-0 provides it.
set -euo pipefail

need=()
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  need+=(libusb-1.0-0)
fi
if [ ${#need[@]} -gt 0 ]; then
  SUDO=""
  if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
  echo "installing system packages: ${need[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}"
fi

cd "$(dirname "$0")/.."
python3 -m pip install -q -e '.[dev]'
