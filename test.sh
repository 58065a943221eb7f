#!/usr/bin/env bash
# Every test of the project, as a newcomer and CI run them. It checks for what the tests
# need and installs what is missing (from Debian's packages: a C compiler, for
# libdeflate, which the build compiles; Slurm and munge, for the
# Slurm runner's test against a real one-machine cluster; chromium and chromium-driver,
# for the viewer's tests in a real browser), checks that the controller compiles without
# the simulated rig, then runs the whole test suite with the
# fault-injection hooks that the crash and full-disk tests need. Extra arguments go to
# `cargo test`.
set -euo pipefail
cd "$(dirname "$0")"

if ! command -v cargo >/dev/null 2>&1; then
  echo "cargo is missing: install Rust (rustup, 1.89 or newer) first" >&2
  exit 1
fi

# System packages: Slurm's daemons and client (slurm-wlm brings munge).
missing=()
{ command -v sbatch && [ -x /usr/sbin/slurmctld ] && [ -x /usr/sbin/slurmd ] && [ -x /usr/sbin/munged ]; } >/dev/null 2>&1 || missing+=(slurm-wlm)
# A C compiler, for libdeflate (the samples' inflater, built from source by its crate).
command -v cc >/dev/null 2>&1 || missing+=(gcc)
# Headless Chromium and its WebDriver, for the viewer's tests in a real browser.
[ -x /usr/bin/chromium ] || missing+=(chromium)
[ -x /usr/bin/chromedriver ] || missing+=(chromium-driver)
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" -eq 0 ]; then
    sudo=()
  elif command -v sudo >/dev/null 2>&1; then
    sudo=(sudo)
  else
    echo "the tests need ${missing[*]} (Debian packages); install them as root: apt-get install -y ${missing[*]}" >&2
    exit 1
  fi
  echo "installing ${missing[*]} (for the build, and the Slurm runner's and the viewer's tests)" >&2
  "${sudo[@]}" apt-get update -qq
  DEBIAN_FRONTEND=noninteractive "${sudo[@]}" apt-get install -y -qq "${missing[@]}" >/dev/null
fi

# The controller alone: no scene renderer linked (tests/it/architecture.rs checks the
# dependency graph; this proves the code behind the feature gates compiles). A check, not
# a build: a second release build of the whole crate costs CI minutes and proves no more.
# All targets, so that the dev-dependencies' features are those of the tests' build and
# CI's lints, and Cargo checks no dependency twice.
cargo check --release --no-default-features -p reflectrig --all-targets

# Two test threads per core: most integration tests wait on serial ptys,
# subprocesses and paced captures, so that one thread per core leaves a core idle for much
# of the run (the integration tests took 506 s with two threads, 401 s with four, here).
# RUST_TEST_THREADS or `-- --test-threads N` still choose.
export RUST_TEST_THREADS="${RUST_TEST_THREADS:-$((2 * $(nproc)))}"
cargo test --workspace --release --features reflectrig/fault-injection "$@"
