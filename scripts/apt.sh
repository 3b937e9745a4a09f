#!/usr/bin/env bash
# Sourced: `ensure_debian_packages PKG...` installs the missing ones with apt
# (as root; otherwise it says what to install and fails).
ensure_debian_packages() {
  [ $# -gt 0 ] || return 0
  if [ "$(id -u)" -ne 0 ]; then
    echo "missing $*; run as root or: sudo apt-get install $*" >&2
    return 1
  fi
  echo "installing $* (Debian packages)" >&2
  DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends "$@" > /tmp/tether-apt.log 2>&1 \
    || { apt-get update > /dev/null 2>&1 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends "$@"; }
}
