#!/usr/bin/env bash
# Set up a fresh machine for avalips development: system packages, a venv, all extras.
# Re-running reuses what is there. Usage: bash tools/setup.sh [light]
set -euo pipefail
cd "$(dirname "$0")/.."

need_apt=()
for pkg in libegl1 libgl1 libgl1-mesa-dri chromium; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need_apt+=("$pkg")
done
command -v npm >/dev/null 2>&1 || need_apt+=(nodejs npm)  # the browser test's driver
if [ "${1:-}" != light ] && [ ${#need_apt[@]} -gt 0 ]; then
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO=sudo
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need_apt[@]}"
fi

[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
if [ "${1:-}" = light ]; then
  .venv/bin/pip install -q -e .
else
  .venv/bin/pip install -q -e '.[all,test]'
  if [ -f tests/browser/package.json ]; then
    (cd tests/browser && npm ci --silent --no-audit --no-fund)
  fi
fi
