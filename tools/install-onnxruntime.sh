#!/usr/bin/env bash
# Installs ONNX Runtime's shared library for the `onnx` feature (ONNX inpainting models) without
# touching the system: the CPU wheel from PyPI, unpacked under ~/.cache/parallax-ort, where
# parallax finds onnxruntime/capi/libonnxruntime.so.* (or set ORT_DYLIB_PATH to it).
# Only the library is used (no numpy, no Python at run time). Needs python3 with pip.
set -euo pipefail
ORT_VERSION="${ORT_VERSION:-1.32.0}"
DEST="${PARALLAX_ORT_DIR:-$HOME/.cache/parallax-ort}"
if ls "$DEST"/onnxruntime/capi/libonnxruntime.so.* >/dev/null 2>&1; then
  echo "ONNX Runtime already in $DEST"
  exit 0
fi
mkdir -p "$DEST"
python3 -m pip install --quiet --disable-pip-version-check --no-deps --target "$DEST" \
  "onnxruntime==${ORT_VERSION}"
ls "$DEST"/onnxruntime/capi/libonnxruntime.so.*
