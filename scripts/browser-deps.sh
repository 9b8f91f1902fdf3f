#!/usr/bin/env bash
# Debian's Chromium for the study server's browser tests (tests/serve/test_browser.py), where missing.
#
#   sudo scripts/browser-deps.sh      # best effort: a failure is reported, and the tests then skip
#
# Playwright's Python package drives it with executable_path=/usr/bin/chromium; `playwright
# install` (a browser download) is never run. The tests find the browser at $TCA_CHROMIUM
# (default /usr/bin/chromium) and skip, saying why, where it is missing.
set -uo pipefail

if command -v chromium >/dev/null || [[ -x /usr/bin/chromium ]]; then
    echo "browser-deps: $(chromium --version 2>/dev/null || echo chromium) is installed"
    exit 0
fi
if [[ $(id -u) != 0 ]]; then
    echo "browser-deps: chromium is missing and installing it needs root; the browser tests will skip" >&2
    exit 0
fi
if ! command -v apt-get >/dev/null; then
    echo "browser-deps: chromium is missing and there is no apt-get; the browser tests will skip" >&2
    exit 0
fi
export DEBIAN_FRONTEND=noninteractive
log=$(mktemp)
if apt-get install -y -q --no-install-recommends chromium >"$log" 2>&1 ||
    { apt-get update -q >>"$log" 2>&1 && apt-get install -y -q --no-install-recommends chromium >>"$log" 2>&1; }; then
    echo "browser-deps: installed $(chromium --version 2>/dev/null || echo chromium)"
else
    echo "browser-deps: apt-get install chromium failed (see $log); the browser tests will skip" >&2
fi
exit 0
