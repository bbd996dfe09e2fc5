#!/usr/bin/env bash
# System libraries apap_mi needs: a libLLVM >= 16 for Dr.Jit's llvm backend (LLVM 15 aborts with
# "Cannot select fminimum"). Installs Debian's libllvm19 when apt exists and none is present.
set -euo pipefail
have_llvm() {
  for f in /usr/lib/x86_64-linux-gnu/libLLVM* /usr/lib/aarch64-linux-gnu/libLLVM* /usr/lib64/libLLVM* /usr/lib/libLLVM* /usr/local/lib/libLLVM*; do
    [ -e "$f" ] || continue
    v=$(basename "$f" | sed -nE 's/^libLLVM[-.]?(so\.)?([0-9]+).*/\2/p')
    [ -n "$v" ] && [ "$v" -ge 16 ] && return 0
  done
  return 1
}
if [ -n "${DRJIT_LIBLLVM_PATH:-}" ] || have_llvm; then
  exit 0
fi
if command -v apt-get >/dev/null 2>&1; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  echo "[setup] installing libllvm19 (Dr.Jit needs libLLVM >= 16)"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libllvm19
else
  echo "[setup] no libLLVM >= 16 found and no apt-get: install LLVM >= 16 and set DRJIT_LIBLLVM_PATH" >&2
  exit 1
fi
