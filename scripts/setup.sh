#!/usr/bin/env bash
# Idempotent provisioning from the package registries only:
#  - .venv/ : Python environment with the pinned versions of export/requirements.txt
#  - .ort/libonnxruntime.so.1.32.0 : the ONNX Runtime shared library the Rust runtime loads
# Re-running when nothing changed takes well under a second.
#
# Usage: scripts/setup.sh [--runtime]
#   --runtime: only the ONNX Runtime library, for what runs the Rust binaries alone (`make demo`,
#   `make install-capi`). It is taken from the pinned onnxruntime wheel, downloaded on its own
#   (about 20 MB) into a .venv that has only pip, instead of installing every package (PyTorch is
#   about 3 GB). A later full run installs the rest into the same .venv.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PY="${PYTHON:-python3}"
REQ="export/requirements.txt"
STAMP=".venv/.requirements.sha256"
ORT_VERSION="$(sed -n 's/^onnxruntime==//p' "$REQ")"
ORT_LIB=".ort/libonnxruntime.so.$ORT_VERSION"
RUNTIME_ONLY=0
case "${1:-}" in
  "") ;;
  --runtime) RUNTIME_ONLY=1 ;;
  *) echo "usage: $0 [--runtime]" >&2; exit 2 ;;
esac
if [[ "$ORT_LIB" != ".ort/libonnxruntime.so.1.32.0" ]]; then
  # The runtime's default path and the README name this version: change them with the pin.
  echo "[setup] error: $REQ pins onnxruntime $ORT_VERSION, the runtime looks for 1.32.0" >&2
  exit 1
fi

want="$(sha256sum "$REQ" | cut -d' ' -f1)"
have="$(cat "$STAMP" 2>/dev/null || true)"
if [[ $RUNTIME_ONLY -eq 0 && ( ! -x .venv/bin/python || "$want" != "$have" ) ]]; then
  echo "[setup] creating .venv with pinned packages from $REQ (first time: ~2 minutes, torch is large)"
  "$PY" -m venv .venv
  .venv/bin/python -m pip install --quiet --disable-pip-version-check --upgrade pip
  .venv/bin/python -m pip install --quiet --disable-pip-version-check -r "$REQ"
  echo "$want" > "$STAMP"
fi

if [[ ! -f "$ORT_LIB" ]]; then
  mkdir -p .ort
  if .venv/bin/python -c 'import onnxruntime' 2>/dev/null; then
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
    cp "$src" "$ORT_LIB.tmp" && mv "$ORT_LIB.tmp" "$ORT_LIB"
    echo "[setup] placed $ORT_LIB (from $src)"
  else
    # The wheel alone, for this machine's platform, and the library out of it (a wheel is a zip).
    [[ -x .venv/bin/python ]] || "$PY" -m venv .venv
    echo "[setup] downloading the onnxruntime $ORT_VERSION wheel (the library only; no other package)"
    tmp="$(mktemp -d)"
    trap 'rm -rf "$tmp"' EXIT
    .venv/bin/python -m pip download --quiet --disable-pip-version-check --no-deps --only-binary=:all: \
      "onnxruntime==$ORT_VERSION" -d "$tmp"
    .venv/bin/python - "$tmp" "$ORT_LIB" <<'PY'
import pathlib, shutil, sys, zipfile
wheels = sorted(pathlib.Path(sys.argv[1]).glob("onnxruntime-*.whl"))
if not wheels:
    sys.exit("[setup] error: pip downloaded no onnxruntime wheel")
name = "onnxruntime/capi/" + pathlib.Path(sys.argv[2]).name
with zipfile.ZipFile(wheels[0]) as z:
    if name not in z.namelist():
        sys.exit(f"[setup] error: {wheels[0].name} has no {name}")
    with z.open(name) as src, open(sys.argv[2] + ".tmp", "wb") as dst:
        shutil.copyfileobj(src, dst)
pathlib.Path(sys.argv[2] + ".tmp").rename(sys.argv[2])
print(f"[setup] placed {sys.argv[2]} (from {wheels[0].name})")
PY
  fi
fi
