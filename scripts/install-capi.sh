#!/usr/bin/env bash
# Installs the C interface for C and C++ deployment binaries under PREFIX:
#   PREFIX/include/mosaic/{mosaic.h,mosaic.hpp}
#   PREFIX/lib/libmosaic_edge.{so,a}
#   PREFIX/lib/mosaic/libonnxruntime.so.1.32.0   (loaded at run time; nothing links against it)
#   PREFIX/share/mosaic/models/mosaic-v1/        (the default model bundle, verified on load)
#   PREFIX/share/mosaic/python/mosaic_edge.py    (the Python binding; it finds PREFIX/lib)
#   PREFIX/lib/pkgconfig/mosaic_edge.pc          (the shared library; the variables ort_library
#                                                 and bundle_dir are the paths to pass as
#                                                 MosaicOptions.ort_library and .bundle_dir;
#                                                 the prefix is taken from the file's own folder,
#                                                 so the installed tree may be moved)
#   PREFIX/lib/pkgconfig/mosaic_edge_static.pc   (the same for the static library)
# Usage: scripts/install-capi.sh PREFIX
# Builds `cargo build --release -p mosaic-capi` first, unless MOSAIC_CAPI_LIB_DIR names a folder
# that holds libmosaic_edge.so and libmosaic_edge.a already (the tests use the ones they built).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
if [[ $# -ne 1 || -z "$1" ]]; then
  echo "usage: $0 PREFIX" >&2
  exit 2
fi
mkdir -p "$1"
PREFIX="$(cd "$1" && pwd)"
ORT_LIB="$ROOT/.ort/libonnxruntime.so.1.32.0"
if [[ ! -f "$ORT_LIB" ]]; then
  echo "[install-capi] error: $ORT_LIB is missing: run scripts/setup.sh (make setup) first" >&2
  exit 1
fi
LIB_DIR="${MOSAIC_CAPI_LIB_DIR:-}"
if [[ -z "$LIB_DIR" ]]; then
  echo "[install-capi] cargo build --release -p mosaic-capi"
  (cd "$ROOT" && cargo build --release --locked -p mosaic-capi)
  LIB_DIR="$ROOT/target/release"
fi
for f in libmosaic_edge.so libmosaic_edge.a; do
  if [[ ! -f "$LIB_DIR/$f" ]]; then
    echo "[install-capi] error: $LIB_DIR/$f is missing" >&2
    exit 1
  fi
done
VERSION="$(sed -n 's/^version = "\(.*\)"/\1/p' "$ROOT/Cargo.toml" | head -n 1)"
BUNDLE="$PREFIX/share/mosaic/models/mosaic-v1"

mkdir -p "$PREFIX/include/mosaic" "$PREFIX/lib/mosaic" "$PREFIX/lib/pkgconfig" "$(dirname "$BUNDLE")"
install -m 644 "$ROOT/capi/include/mosaic.h" "$ROOT/capi/include/mosaic.hpp" "$PREFIX/include/mosaic/"
install -m 755 "$LIB_DIR/libmosaic_edge.so" "$PREFIX/lib/"
install -m 644 "$LIB_DIR/libmosaic_edge.a" "$PREFIX/lib/"
install -m 755 "$ORT_LIB" "$PREFIX/lib/mosaic/"
mkdir -p "$PREFIX/share/mosaic/python"
install -m 644 "$ROOT/capi/python/mosaic_edge.py" "$PREFIX/share/mosaic/python/"
rm -rf "$BUNDLE.tmp" && cp -r "$ROOT/models/mosaic-v1" "$BUNDLE.tmp" && rm -rf "$BUNDLE" && mv "$BUNDLE.tmp" "$BUNDLE"
# pc FILE LIBS: a pkg-config file for linking with LIBS. The static library also needs what
# `rustc --print native-static-libs` lists besides libc.
pc() {
  cat > "$PREFIX/lib/pkgconfig/$1" <<PC
# Relocatable: the prefix is found from this file's folder (PREFIX/lib/pkgconfig), so the tree
# may be moved or copied to a target's root file system as a whole. Installed as $PREFIX.
prefix=\${pcfiledir}/../..
libdir=\${prefix}/lib
includedir=\${prefix}/include
ort_library=\${libdir}/mosaic/$(basename "$ORT_LIB")
bundle_dir=\${prefix}/share/mosaic/models/mosaic-v1

Name: ${1%.pc}
Description: MosaicIMU Edge: IMU-only pose pipeline (neural inertial odometry + EKF), C interface
Version: $VERSION
Cflags: -I\${includedir}/mosaic
Libs: $2
PC
}
pc mosaic_edge.pc '-L${libdir} -lmosaic_edge'
pc mosaic_edge_static.pc '${libdir}/libmosaic_edge.a -ldl -lgcc_s -lutil -lrt -lpthread -lm'
echo "[install-capi] installed mosaic_edge $VERSION under $PREFIX"
echo "[install-capi] build with: PKG_CONFIG_PATH=$PREFIX/lib/pkgconfig pkg-config --cflags --libs mosaic_edge"
