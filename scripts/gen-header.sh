#!/usr/bin/env bash
# Regenerates include/powerbev.h from src/capi.rs with cbindgen (the crate, through the test
# helper, so no cbindgen binary is needed; the test `header_is_current` checks it).
set -euo pipefail
cd "$(dirname "$0")/.."
POWERBEV_WRITE_HEADER=1 cargo test --release --test capi header_is_current -- --exact --quiet
