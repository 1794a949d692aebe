#!/usr/bin/env bash
# Chromium and its chromedriver for the operator console's browser test (tests/serving/test_console_browser.py),
# called by `make setup`. Selenium drives the installed browser; nothing is downloaded by Selenium itself.
#
# Found already (on PATH, or at $COLLABVLA_CHROMIUM and $COLLABVLA_CHROMEDRIVER): nothing to do. Else, on Debian
# run as root, `apt-get install chromium chromium-driver` from the machine's own package mirror. Anywhere else it
# says what to install and exits 0: the browser test then fails and names what is missing.
# COLLABVLA_SKIP_BROWSER=1 skips this step.
set -euo pipefail

say() { echo "setup_browser: $*"; }

if [[ "${COLLABVLA_SKIP_BROWSER:-0}" == "1" ]]; then
  say "COLLABVLA_SKIP_BROWSER=1, skipping"; exit 0
fi
browser="${COLLABVLA_CHROMIUM:-$(command -v chromium || command -v chromium-browser || command -v google-chrome || true)}"
driver="${COLLABVLA_CHROMEDRIVER:-$(command -v chromedriver || true)}"
if [[ -n "$browser" && -x "$browser" && -n "$driver" && -x "$driver" ]]; then
  say "found $browser and $driver"; exit 0
fi
# shellcheck disable=SC1091
. /etc/os-release
if [[ "${ID:-}" == "debian" && "$(id -u)" == "0" ]] && command -v apt-get >/dev/null; then
  say "installing chromium and chromium-driver (apt-get, the machine's own mirror)"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends chromium chromium-driver >/dev/null
  say "installed $(command -v chromium) and $(command -v chromedriver)"
  exit 0
fi
say "warning: no Chromium/chromedriver found and cannot install them here (needs Debian and root)." >&2
say "Install Chromium and a matching chromedriver, or set COLLABVLA_CHROMIUM and COLLABVLA_CHROMEDRIVER;" >&2
say "until then the console's browser test fails." >&2
