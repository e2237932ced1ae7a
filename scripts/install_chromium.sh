#!/usr/bin/env bash
# Install Debian's `chromium` for the browser tests (api_tests/test_pages.py), when it is missing and
# apt-get can be used (root, or sudo without a password). Never fails the caller: when Chromium cannot be
# installed, the reason goes to $1 (default .venv/chromium-install.txt), and the browser tests skip
# quoting it. Run by `make install`.
set -u
reason_file="${1:-.venv/chromium-install.txt}"
mkdir -p "$(dirname "$reason_file")"

if command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1; then
    rm -f "$reason_file"
    exit 0
fi
say() { printf '%s\n' "$*" >"$reason_file"; echo "chromium: $*" >&2; exit 0; }

if ! command -v apt-get >/dev/null 2>&1; then
    say "no Chromium and no apt-get on this machine: install Chromium by hand for the browser tests"
fi
if [ "$(id -u)" -eq 0 ]; then
    SUDO=""
elif command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then
    SUDO="sudo -n"
else
    say "no Chromium, and apt-get needs root: run 'sudo apt-get install -y chromium'"
fi

log="$(mktemp)"
install() {
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q --no-install-recommends \
        -o DPkg::Lock::Timeout=300 chromium >>"$log" 2>&1
}
echo "chromium: installing Debian's chromium for the browser tests (apt-get)" >&2
if ! install; then  # stale or missing package lists: update them once and retry
    $SUDO apt-get update -q -o DPkg::Lock::Timeout=300 >>"$log" 2>&1
    if ! install; then
        tail_line="$(grep -v '^\s*$' "$log" | tail -n 1)"
        rm -f "$log"
        say "no Chromium: 'apt-get install chromium' failed: ${tail_line}"
    fi
fi
rm -f "$log" "$reason_file"
echo "chromium: installed $(command -v chromium)" >&2
