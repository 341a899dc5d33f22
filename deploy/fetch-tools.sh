#!/usr/bin/env bash
# Installs the tools that check the deploy files the way their consumers read them, into
# <repo>/.tools (nothing system-wide):
#   - promtool and prometheus, from Debian's `prometheus` package (the .deb is downloaded with
#     `apt-get download` and unpacked; the package is not installed, so no service starts);
#   - kubernetes-validate, from PyPI, with the Kubernetes JSON schemas it ships (offline).
# Idempotent: does nothing when both are there. A tool that cannot be installed fails the script
# with a line naming it. Usage: deploy/fetch-tools.sh (make test calls it).
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
tools="$root/.tools"
kv_version="1.37.0"
mkdir -p "$tools"

fail() {
  echo "fetch-tools: $*" >&2
  exit 1
}

if [ ! -x "$tools/prometheus/usr/bin/promtool" ]; then
  command -v apt-get >/dev/null 2>&1 || fail "promtool: apt-get is needed to fetch Debian's prometheus package"
  command -v dpkg-deb >/dev/null 2>&1 || fail "promtool: dpkg-deb is needed to unpack Debian's prometheus package"
  work="$(mktemp -d)"
  trap 'rm -rf "$work"' EXIT
  echo "fetch-tools: downloading Debian's prometheus package (promtool)" >&2
  if ! (cd "$work" && apt-get download prometheus >/dev/null 2>&1); then
    # A fresh machine may have no package lists yet.
    apt-get update -qq >/dev/null 2>&1 || fail "promtool: apt-get update failed (root is needed for the package lists)"
    (cd "$work" && apt-get download prometheus >/dev/null 2>&1) || fail "promtool: apt-get download prometheus failed"
  fi
  deb=$(ls "$work"/prometheus_*.deb 2>/dev/null | head -n 1)
  [ -n "$deb" ] || fail "promtool: no prometheus .deb was downloaded"
  rm -rf "$tools/prometheus"
  dpkg-deb -x "$deb" "$tools/prometheus" || fail "promtool: cannot unpack $deb"
  "$tools/prometheus/usr/bin/promtool" --version >/dev/null 2>&1 || fail "promtool: the unpacked promtool does not run"
fi

if ! PYTHONPATH="$tools/python" python3 -c "import kubernetes_validate" >/dev/null 2>&1; then
  command -v python3 >/dev/null 2>&1 || fail "kubernetes-validate: python3 with pip is needed"
  echo "fetch-tools: installing kubernetes-validate $kv_version from PyPI" >&2
  rm -rf "$tools/python"
  python3 -m pip install --quiet --disable-pip-version-check --target "$tools/python" \
    "kubernetes-validate==$kv_version" >/dev/null 2>&1 || fail "kubernetes-validate: pip install failed"
  PYTHONPATH="$tools/python" python3 -c "import kubernetes_validate" >/dev/null 2>&1 ||
    fail "kubernetes-validate: installed but does not import"
fi
