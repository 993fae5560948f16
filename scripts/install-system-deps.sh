#!/usr/bin/env bash
# Debian packages the worker and the tests need: bubblewrap (the sandbox), git (fetching
# policy repositories), setpriv from util-linux (the sandbox drops to an unprivileged uid),
# redis-server and PostgreSQL (the queue and the production database).
set -euo pipefail

PACKAGES=(bubblewrap git util-linux redis-server postgresql chromium)
missing=()
for package in "${PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$package" 2>/dev/null | grep -q "install ok installed" \
        || missing+=("$package")
done
if [ "${#missing[@]}" -gt 0 ]; then
    SUDO=""
    if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi
