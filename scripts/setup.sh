#!/usr/bin/env bash
# Install facestim into ./.venv on a fresh Debian 12 machine (idempotent).
# Installs libllvm19 when no LLVM >= 16 is present (Mitsuba's llvm_ad_* variants abort on LLVM 15).
set -euo pipefail
cd "$(dirname "$0")/.."
if ! ls /usr/lib/*/libLLVM-1[6-9]*.so* /usr/lib/*/libLLVM.so.1[6-9]* >/dev/null 2>&1; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    (apt-get update -qq && apt-get install -y -qq libllvm19) >/dev/null 2>&1 \
      || echo "setup: could not install libllvm19; Mitsuba will fall back to scalar_rgb" >&2
  else
    echo "setup: no LLVM >= 16 found and cannot apt-get install libllvm19; Mitsuba will fall back to scalar_rgb" >&2
  fi
fi
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install -q --disable-pip-version-check --upgrade pip
.venv/bin/python -m pip install -q --disable-pip-version-check -e '.[test]'
# Opt-in (FACESTIM_BROWSER_TESTS=1): Debian's chromium and the playwright wheel for the explorer's
# headless-browser test; measured here: apt-get 82 s, 113 MB download, 479 MB on disk; the wheel
# 170 MB installed. Without them tests/serve/test_explorer.py skips with the reason.
if [ "${FACESTIM_BROWSER_TESTS:-0}" = 1 ]; then
  if ! command -v chromium >/dev/null 2>&1 && command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium) >/dev/null 2>&1 \
      || echo "setup: could not install chromium; the explorer's browser test will skip" >&2
  fi
  .venv/bin/python -m pip install -q --disable-pip-version-check -e '.[test,browser]' \
    || echo "setup: could not install playwright; the explorer's browser test will skip" >&2
fi
