#!/usr/bin/env bash
# Debian's Chromium for the browser tests (tests/test_web.py -m browser) and benchmarks/browser_latency.py.
# Playwright drives this system browser (executable_path); `playwright install` is never needed.
# Idempotent: does nothing when a Chromium is already there. Needs root (CI runs as root).
set -euo pipefail
if command -v chromium >/dev/null 2>&1 || [ -x /usr/bin/chromium ]; then
    echo "chromium: $(chromium --version 2>/dev/null || echo present)"
    exit 0
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends chromium fonts-dejavu-core >/dev/null
echo "chromium: $(chromium --version 2>/dev/null)"
