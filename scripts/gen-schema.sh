#!/usr/bin/env bash
# Regenerates weights-schema/*.json from the engine (the test `schema_files_are_current`
# checks they are current).
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --quiet
for preset in long short; do
  ./target/release/powerbev schema --preset $preset --out weights-schema/$preset.json
  ./target/release/powerbev schema --preset $preset --encoder efficientnet-b0 --out weights-schema/$preset-b0.json
done
ls -l weights-schema
