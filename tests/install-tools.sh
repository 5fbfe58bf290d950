#!/usr/bin/env bash
# The system tools the tests need, on Debian/Ubuntu, then the web-viewer test's npm packages:
#
#   bash tests/install-tools.sh        (as root; the README's test command runs it)
#
# mesa-vulkan-drivers: a software Vulkan driver (lavapipe) for the headless Rerun viewer;
# chromium: headless browser for the web viewer; nodejs, npm: playwright-core drives it;
# iproute2 (ip, tc): the network-namespace testbed; nftables: the testbed's loss without netem;
# openssl: TLS test certificates. Installs only what is missing (apt-get update first). Not root
# and something missing: prints the install line and exits 1 without installing anything.
# tests/helpers.py `need_tool` skips a test whose tool is missing (fails it when CI is set).
set -euo pipefail
cd "$(dirname "$0")/.."

missing=()
dpkg -s mesa-vulkan-drivers >/dev/null 2>&1 || missing+=(mesa-vulkan-drivers)
command -v chromium >/dev/null 2>&1 || missing+=(chromium)
command -v node >/dev/null 2>&1 || missing+=(nodejs)
command -v npm >/dev/null 2>&1 || missing+=(npm)   # nodesource's nodejs brings its own npm
command -v ip >/dev/null 2>&1 || missing+=(iproute2)
command -v nft >/dev/null 2>&1 || missing+=(nftables)
command -v openssl >/dev/null 2>&1 || missing+=(openssl)

if [ ${#missing[@]} -gt 0 ]; then
  line="apt-get update && apt-get install -y --no-install-recommends ${missing[*]}"
  if [ "$(id -u)" -ne 0 ]; then
    echo "install-tools: missing ${missing[*]}; as root run:" >&2
    echo "  $line" >&2
    echo "then run this script again (or run the tests now: those needing them skip)" >&2
    exit 1
  fi
  echo "install-tools: installing ${missing[*]}" >&2
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

# playwright-core (no bundled browser) for tests/viewer/screenshot.mjs, from the lockfile
(cd tests/viewer && npm ci --silent --no-audit --no-fund)
