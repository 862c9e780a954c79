#!/usr/bin/env bash
# The browser tests (pytest -m browser) drive the system's Chromium: Playwright's own browser download
# cannot work here.  Install Debian's chromium package where it is missing and we may (root, apt);
# else say so in one line (the tests then skip, or fail under MRR_HIL_REQUIRE_BROWSER=1).
set -u
for b in chromium chromium-browser google-chrome google-chrome-stable; do
    command -v "$b" >/dev/null 2>&1 && exit 0
done
[ -n "${MRR_HIL_CHROMIUM:-}" ] && [ -x "${MRR_HIL_CHROMIUM}" ] && exit 0
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "browser tests: installing Debian's chromium package (apt-get)" >&2
    # `make test` runs the vcan suite's set-up beside this one: one apt-get at a time (tools/vcan/run_suite.py)
    exec 9>/tmp/mrr-hil-apt.lock
    flock 9
    if (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium) >/dev/null 2>&1; then
        exit 0
    fi
    echo "browser tests: apt-get could not install chromium; they will skip (fail under MRR_HIL_REQUIRE_BROWSER=1)" >&2
    exit 0
fi
echo "browser tests: no Chromium and no root apt-get to install it (apt-get install chromium, or set MRR_HIL_CHROMIUM); they will skip" >&2
exit 0
