#!/usr/bin/env bash
# Set up a fresh machine for avalips development: system packages, a venv, all extras.
# Re-running reuses what is there. Usage: bash tools/setup.sh [light]
# Each step prints a "setup:" line and pip lists what it collects (a first full install
# takes minutes: torch from PyPI brings 4 GB of CUDA libraries, see the README).
set -euo pipefail
cd "$(dirname "$0")/.."

step() { echo "setup: $*"; }

need_apt=()
for pkg in libegl1 libgl1 libgl1-mesa-dri chromium; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need_apt+=("$pkg")
done
command -v npm >/dev/null 2>&1 || need_apt+=(nodejs npm)  # the browser test's driver
if [ "${1:-}" != light ] && [ ${#need_apt[@]} -gt 0 ]; then
  step "system packages: ${need_apt[*]}"
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO=sudo
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need_apt[@]}"
fi

if [ ! -x .venv/bin/python ]; then
  step "creating .venv"
  python3 -m venv .venv
fi
step "pip itself"
.venv/bin/python -m pip install -q --upgrade pip
# Before the rename to avalips-lipsync this checkout installed itself as "avalips" (the
# PyPI project of that name is someone else's and is never installed here): drop the stale
# records, the venv's and the build's in src/, so one distribution owns package and command.
if compgen -G ".venv/lib/python3*/site-packages/avalips-[0-9]*.dist-info" >/dev/null; then
  step "removing the pre-rename distribution 'avalips' from .venv"
  .venv/bin/python -m pip uninstall -y -q avalips
fi
rm -rf src/avalips.egg-info
# pip without -q: one line per package collected, so a log shows progress (--progress-bar
# off: a redrawn bar is noise in a log)
pip_install() {
  .venv/bin/python -m pip install --progress-bar off "$@" \
    | { grep -v '^Requirement already satisfied' || true; }  # pip's own status still counts
}
if [ "${1:-}" = light ]; then
  step "the light runtime, editable (pip install -e .)"
  pip_install -e .
else
  step "avalips-lipsync with every extra and the test tools, editable (pip install -e '.[all,test]')"
  pip_install -e '.[all,test]'
  if [ -f tests/browser/package.json ]; then
    step "the browser test's npm packages"
    (cd tests/browser && npm ci --silent --no-audit --no-fund)
  fi
fi
.venv/bin/python -c "import avalips" || { echo "setup: failed: avalips does not import" >&2; exit 1; }
step "done: .venv/bin/avalips, .venv/bin/python -m pytest"
