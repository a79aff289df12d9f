#!/usr/bin/env bash
# The README's test command on a fresh Debian machine with Rust: installs the one system
# package the tests need when it is missing (headless Chromium, for the browser tests of the
# live view and the report), then runs the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v chromium-headless-shell >/dev/null 2>&1 && ! command -v chromium >/dev/null 2>&1; then
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq
    $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium-headless-shell >/dev/null
fi
exec cargo test --workspace --release "$@"
