#!/usr/bin/env bash
# Every test of the project, as a newcomer and CI run them. It checks for what the tests
# need (today Rust alone; installs of system packages go here), checks that the controller builds without
# the simulated rig, then runs the whole test suite with the fault-injection hooks that
# the crash and full-disk tests need. Extra arguments go to `cargo test`.
set -euo pipefail
cd "$(dirname "$0")"

if ! command -v cargo >/dev/null 2>&1; then
  echo "cargo is missing: install Rust (rustup, 1.85 or newer) first" >&2
  exit 1
fi

# The controller alone: no scene renderer linked (tests/architecture.rs checks the
# dependency graph; this proves the code behind the feature gates compiles).
cargo build --release --no-default-features -p reflectrig --bin reflectrig

cargo test --workspace --release --features reflectrig/fault-injection "$@"
