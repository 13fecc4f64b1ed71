#!/bin/bash
# Install the Debian packages listed in a file (default docker/packages.txt) that are
# not installed yet. Does nothing, and needs no root, when all are there.
set -euo pipefail

list=${1:-$(dirname "$0")/../docker/packages.txt}
wanted=$(sed 's/#.*//' "$list" | xargs)

missing=()
for pkg in $wanted; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q 'ok installed' || missing+=("$pkg")
done
[ ${#missing[@]} -eq 0 ] && exit 0

if [ "$(id -u)" -ne 0 ]; then
    echo "Missing Debian packages: ${missing[*]}" >&2
    echo "Install them once with: sudo $0 $list" >&2
    exit 1
fi
echo "Installing Debian packages: ${missing[*]}"
export DEBIAN_FRONTEND=noninteractive
apt-get update
apt-get install -y --no-install-recommends "${missing[@]}"
