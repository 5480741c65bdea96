#!/usr/bin/env bash
# Idempotent provisioning from the package registries only:
#  - .venv/ : Python environment with the pinned versions of export/requirements.txt
#  - .ort/libonnxruntime.so.1.32.0 : the ONNX Runtime shared library the Rust runtime loads
# Re-running when nothing changed takes well under a second.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PY="${PYTHON:-python3}"
REQ="export/requirements.txt"
STAMP=".venv/.requirements.sha256"
ORT_LIB=".ort/libonnxruntime.so.1.32.0"

want="$(sha256sum "$REQ" | cut -d' ' -f1)"
have="$(cat "$STAMP" 2>/dev/null || true)"
if [[ ! -x .venv/bin/python || "$want" != "$have" ]]; then
  echo "[setup] creating .venv with pinned packages from $REQ (first time: ~2 minutes, torch is large)"
  "$PY" -m venv .venv
  .venv/bin/python -m pip install --quiet --disable-pip-version-check --upgrade pip
  .venv/bin/python -m pip install --quiet --disable-pip-version-check -r "$REQ"
  echo "$want" > "$STAMP"
fi

if [[ ! -f "$ORT_LIB" ]]; then
  src="$(.venv/bin/python - <<'PY'
import pathlib, onnxruntime
capi = pathlib.Path(onnxruntime.__file__).parent / "capi"
libs = sorted(capi.glob("libonnxruntime.so.*"))
print(libs[0] if libs else "")
PY
)"
  if [[ -z "$src" ]]; then
    echo "[setup] error: onnxruntime wheel has no libonnxruntime.so.* under capi/" >&2
    exit 1
  fi
  mkdir -p .ort
  cp "$src" "$ORT_LIB.tmp" && mv "$ORT_LIB.tmp" "$ORT_LIB"
  echo "[setup] placed $ORT_LIB (from $src)"
fi

