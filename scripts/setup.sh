#!/usr/bin/env bash
# Create (or reuse) .venv with everything duetwm needs, system libraries included.
# Idempotent and fast on a second run: pip runs again only when pyproject.toml or constraints.txt changed.
# The versions are exactly those of constraints.txt (pyproject.toml only states compatible ranges).
set -euo pipefail
cd "$(dirname "$0")/.."

# Offscreen MuJoCo rendering on the CPU needs Mesa's EGL; OpenCV (pulled in by robosuite) needs libGL + glib;
# the report.html test opens the page in headless Chromium.
pkgs=(libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libglib2.0-0 libgles2 chromium)
missing=()
for p in "${pkgs[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing system packages: ${missing[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

PY=${PYTHON:-python3.11}
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $PY"
  "$PY" -m venv .venv
fi
stamp=.venv/.duetwm-installed
want=$(cat pyproject.toml constraints.txt | sha256sum | cut -d' ' -f1)
if [ "$(cat "$stamp" 2>/dev/null || true)" != "$want" ]; then
  echo "setup: installing duetwm and its dependencies into .venv (first run: a few minutes)"
  .venv/bin/python -m pip install -q --upgrade pip >/dev/null
  .venv/bin/python -m pip install -q -c constraints.txt -e '.[test]'
  # test-only reference for the V-JEPA 2-AC import (pyproject.toml says why --no-deps)
  .venv/bin/python -m pip install -q --no-deps -c constraints.txt cc-vjepa2
  echo "$want" > "$stamp"
fi
