#!/usr/bin/env bash
# The test command (README "Set-up", and what CI runs through .ci/run).
#
#   scripts/test.sh
#
# 1. a Python venv (.venv) with the foreign clients and reference implementations the tests
#    compare against (eclipse-zenoh, mcap, vqf, ...; never torch);
# 2. reference outputs that are computed, not committed (the BROAD trials' reference scores);
# 3. the training pipeline's torch-free tests, then the whole workspace's tests (debug profile).
#
# Shared reference data is read from ../shared/data beside the checkout (PIGGYBACK_SHARED_DATA
# overrides). With PIGGYBACK_REQUIRE_SHARED_DATA=1 (CI sets it) a missing file fails the run;
# without it, tests that need the data say SKIP and pass.
set -euo pipefail
cd "$(dirname "$0")/.."

if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
.venv/bin/pip install -q --disable-pip-version-check \
  -r tests/python/requirements.txt \
  -r plugins/rae-odometry/golden/requirements.txt

export PIGGYBACK_PYTHON="$PWD/.venv/bin/python"
export PIGGYBACK_SHARED_DATA="${PIGGYBACK_SHARED_DATA:-$PWD/../shared/data}"
export PIGGYBACK_BROAD_CACHE="$PWD/target/piggyback-broad-cache"

if [ -d "$PIGGYBACK_SHARED_DATA/broad" ]; then
  .venv/bin/python plugins/rae-odometry/golden/vqf_reference.py broad \
    --broad-dir "$PIGGYBACK_SHARED_DATA/broad" --out "$PIGGYBACK_BROAD_CACHE"
elif [ "${PIGGYBACK_REQUIRE_SHARED_DATA:-0}" = 1 ]; then
  echo "PIGGYBACK_REQUIRE_SHARED_DATA=1 but $PIGGYBACK_SHARED_DATA/broad is missing" >&2
  exit 1
fi

# The training pipeline's data-format and CLI tests (torch-free; the torch ones skip).
.venv/bin/python -m pytest -q training/tests

# The lean edge build (README "The edge build"): it compiles, and links none of the offline
# tools. Built before the tests, which rebuild the full binary they run.
if cargo tree --locked -p piggyback --no-default-features --features edge -e normal --prefix none \
  | grep -E '^(plotters|piggyback-sim|piggyback-eval|freetype)'; then
  echo "the edge build links an offline tool (above)" >&2
  exit 1
fi
cargo build --locked -p piggyback --no-default-features --features edge
# The stage executable links the stages and the SDK only: no daemon, fleet (zenoh) or tools.
if cargo tree --locked -p piggyback-stages -e normal --prefix none \
  | grep -E '^(piggyback v|zenoh v|plotters|piggyback-sim|piggyback-eval|hyper v)'; then
  echo "the stage executable links the daemon, the fleet or an offline tool (above)" >&2
  exit 1
fi

cargo test --workspace --locked
