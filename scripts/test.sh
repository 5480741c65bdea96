#!/usr/bin/env bash
# The whole test suite: Rust (every crate), the API docs (rustdoc, warnings as errors) and Python
# (export/, data, cross-language parity).
# Fails if any test fails.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
export MOSAIC_ORT_LIB="${MOSAIC_ORT_LIB:-$ROOT/.ort/libonnxruntime.so.1.32.0}"
status=0
echo "== Rust tests"
cargo test --workspace --locked --no-fail-fast || status=1
echo "== API docs (rustdoc warnings are errors: broken links, stray HTML)"
RUSTDOCFLAGS="-D warnings" cargo doc --workspace --locked --no-deps --quiet || status=1
echo "== Python tests"
.venv/bin/python -m pytest -q export/tests || status=1
if [[ $status -ne 0 ]]; then
  echo "== FAILED: see the failures above" >&2
fi
exit $status
