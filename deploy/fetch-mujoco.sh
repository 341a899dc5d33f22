#!/usr/bin/env bash
# Installs MuJoCo's shared library for the build: downloads the official `mujoco` wheel from PyPI
# with pip (no hard-coded URL; pip checks the index's hash), and unpacks only libmujoco into
# <repo>/.mujoco/lib, which `.cargo/config.toml` points mujoco-rs and the rpath at.
# Idempotent: does nothing when the library is already there. Usage: deploy/fetch-mujoco.sh
set -euo pipefail

version="3.17.0"
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
dest="$root/.mujoco/lib"
lib="libmujoco.so.$version"

if [ -f "$dest/$lib" ] && [ -L "$dest/libmujoco.so" ]; then
  exit 0
fi

python=""
for candidate in python3 python; do
  if command -v "$candidate" >/dev/null 2>&1; then python="$candidate"; break; fi
done
if [ -z "$python" ] || ! "$python" -m pip --version >/dev/null 2>&1; then
  echo "fetch-mujoco: python3 with pip is needed to fetch MuJoCo $version (Debian: apt-get install python3-pip)" >&2
  exit 1
fi

work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

echo "fetch-mujoco: downloading the mujoco==$version wheel from PyPI" >&2
if ! "$python" -m pip download --quiet --disable-pip-version-check --no-deps --only-binary=:all: \
     --dest "$work" "mujoco==$version" >&2; then
  echo "fetch-mujoco: pip could not download mujoco==$version (is PyPI reachable?)" >&2
  exit 1
fi

wheel="$(ls "$work"/mujoco-"$version"-*.whl 2>/dev/null | head -n 1)"
if [ -z "$wheel" ]; then
  echo "fetch-mujoco: pip returned no mujoco $version wheel for this platform" >&2
  exit 1
fi

# A wheel is a zip file; Python's own zipfile module unpacks it, so no `unzip` is needed.
"$python" - "$wheel" "$work/unpacked" "mujoco/$lib" <<'PY'
import sys, zipfile
wheel, out, member = sys.argv[1:4]
with zipfile.ZipFile(wheel) as z:
    if member not in z.namelist():
        sys.exit(f"fetch-mujoco: {member} is not in {wheel}")
    z.extract(member, out)
PY

mkdir -p "$dest"
# Move into place atomically so an interrupted run never leaves a half-written library behind.
cp "$work/unpacked/mujoco/$lib" "$dest/.$lib.tmp"
mv "$dest/.$lib.tmp" "$dest/$lib"
ln -sfn "$lib" "$dest/libmujoco.so"
echo "fetch-mujoco: MuJoCo $version installed in $dest" >&2
