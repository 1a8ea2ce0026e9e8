#!/usr/bin/env bash
# Install the engine on Debian with Python 3.11: the system packages first, then the package.
#   bash scripts/install.sh
# Open3D (open3d-cpu) loads libusb-1.0 at import time; Debian's libusb-1.0-0 provides it.
# The test of `sfm compare` loads its HTML report in headless Chromium (Debian's chromium; the
# test skips without it). Packages already there are left alone, so a second run installs nothing.
set -euo pipefail

need=()
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  need+=(libusb-1.0-0)
fi
if ! command -v chromium >/dev/null 2>&1; then
  need+=(chromium)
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
