#!/usr/bin/env bash
# The whole test suite: formatting, lints, and every test of every crate (the README's test
# command; .ci/run calls this same script).
set -euo pipefail
cd "$(dirname "$0")/.."
if command -v sccache >/dev/null 2>&1 && [ -z "${RUSTC_WRAPPER:-}" ]; then
  export RUSTC_WRAPPER=sccache
fi
cargo fmt --all --check
cargo clippy --workspace --all-targets -- -D warnings
cargo test --workspace --all-targets
