#!/usr/bin/env bash
# The release bundle (`make dist`): dist/ccqd-VERSION-x86_64-linux.tar.gz
# and the Python client's wheel dist/ccqd_client-VERSION-py3-none-any.whl.
#
#   scripts/dist.sh [--profile release|debug] [--out DIR] [--no-build]
#
# The bundle holds bin/ccqd and bin/ccqd-envserver, lib/libmujoco.so.3.17.0
# with its soname links, configs/, scripts/make-certs.sh, the user's pages of
# docs/, the wheel under python/, the license files and a short README
# (docs/bundle.md). It prints the newest glibc symbol version the binaries
# need (objdump -T). ccqd-envserver finds libmujoco through the RUNPATH
# $ORIGIN/../lib, never through a path of the build machine: the clone's own
# builds keep their rpath to .mujoco/, and the bundle's copy is rewritten
# with patchelf. --profile debug bundles the debug build (the bundle test in
# `make test` does, so that it builds nothing in release); --no-build
# bundles what target/ already holds.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
profile=release out="$root/dist" build=1
while [ $# -gt 0 ]; do
  case "$1" in
    --profile) profile=${2:?--profile needs release or debug}; shift 2 ;;
    --out) out=${2:?--out needs a directory}; shift 2 ;;
    --no-build) build=0; shift ;;
    -h|--help) sed -n '2,16p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "dist: unknown argument '$1' (see scripts/dist.sh --help)" >&2; exit 2 ;;
  esac
done
case "$profile" in release|debug) ;; *) echo "dist: --profile is release or debug, got '$profile'" >&2; exit 2 ;; esac
[ "$(uname -s)-$(uname -m)" = Linux-x86_64 ] || { echo "dist: bundles are built for Linux x86-64; this is $(uname -s)-$(uname -m)" >&2; exit 1; }

version=$(sed -n '/^\[workspace.package\]/,/^\[/s/^version = "\(.*\)"/\1/p' "$root/Cargo.toml")
[ -n "$version" ] || { echo "dist: no version in Cargo.toml's [workspace.package]" >&2; exit 1; }
name="ccqd-$version-x86_64-linux"
mujoco=$("$root/scripts/provision-mujoco.sh")
lib=$(cd "$mujoco" && ls libmujoco.so.*.*.* | head -n 1)

# Tools, in a virtualenv of their own: patchelf and the wheel's build backend.
tools="$root/.venv-dist"
needs="patchelf setuptools>=77 wheel"
if [ ! -x "$tools/bin/patchelf" ] || [ "$(cat "$tools/.ccqd-dist-tools" 2>/dev/null)" != "$needs" ]; then
  python3 -m venv "$tools" || { echo "dist: python3 -m venv failed (need Python >= 3.9 with venv)" >&2; exit 1; }
  # shellcheck disable=SC2086
  "$tools/bin/pip" install --quiet --disable-pip-version-check $needs
  echo "$needs" >"$tools/.ccqd-dist-tools"
fi
patchelf="$tools/bin/patchelf"

target="${CARGO_TARGET_DIR:-$root/target}/$profile"
if [ "$build" = 1 ]; then
  flag=$([ "$profile" = release ] && echo --release || true)
  (cd "$root" && cargo build $flag --workspace --bins)
fi
for b in ccqd ccqd-envserver; do
  [ -x "$target/$b" ] || { echo "dist: $target/$b is missing (build it, or drop --no-build)" >&2; exit 1; }
done

stage=$(mktemp -d)
trap 'rm -rf "$stage"' EXIT
dir="$stage/$name"
mkdir -p "$dir/bin" "$dir/lib" "$dir/scripts" "$dir/docs" "$dir/python" "$out"
cp "$target/ccqd" "$target/ccqd-envserver" "$dir/bin/"
# Line tables are for developers; the symbols stay, for backtraces.
if command -v strip >/dev/null; then
  strip --strip-debug "$dir"/bin/*
fi
for b in "$dir"/bin/*; do
  # Only ccqd-envserver links libmujoco; a binary with no rpath keeps none.
  if [ -n "$("$patchelf" --print-rpath "$b")" ]; then
    "$patchelf" --set-rpath '$ORIGIN/../lib' "$b"
  fi
done
cp "$mujoco/$lib" "$dir/lib/"
soname=$("$patchelf" --print-soname "$dir/lib/$lib")
[ "$soname" = "$lib" ] || ln -s "$lib" "$dir/lib/$soname"
ln -s "$lib" "$dir/lib/libmujoco.so"
cp -r "$root/configs" "$dir/"
cp "$root/scripts/make-certs.sh" "$dir/scripts/"
# The pages a user of the bundle reads (the rest are about the clone).
for page in deployment troubleshooting tutorial own-simulator configuration; do
  cp "$root/docs/$page.md" "$dir/docs/"
done
cp "$root/docs/bundle.md" "$dir/README.md"
cp "$root/LICENSE-MIT" "$root/LICENSE-APACHE" "$dir/"

# The Python client's wheel, beside the tarball and inside it.
rm -f "$out"/ccqd_client-*.whl
"$tools/bin/pip" wheel --quiet --disable-pip-version-check --no-deps --no-build-isolation \
  -w "$out" "$root/clients/python" >"$stage/wheel.log" 2>&1 \
  || { cat "$stage/wheel.log" >&2; echo "dist: building the Python wheel failed" >&2; exit 1; }
rm -rf "$root/clients/python/build" "$root/clients/python"/*.egg-info
cp "$out"/ccqd_client-*.whl "$dir/python/"

# The bundle stands alone: nothing of this machine's paths in its binaries.
for b in "$dir"/bin/*; do
  rpath=$("$patchelf" --print-rpath "$b")
  case "$rpath" in ''|'$ORIGIN/../lib') ;; *) echo "dist: $b still has rpath $rpath" >&2; exit 1 ;; esac
  missing=$(cd / && env -i /usr/bin/ldd "$b" | grep 'not found' || true)
  [ -z "$missing" ] || { echo "dist: $b: libraries not found: $missing" >&2; exit 1; }
done

glibc=$(objdump -T "$dir"/bin/* 2>/dev/null | grep -o 'GLIBC_[0-9.]*' | sort -uV | tail -n 1 || true)
echo "dist: the binaries need ${glibc:-an unknown glibc version} or newer" >&2

tar -C "$stage" -czf "$out/$name.tar.gz.part" "$name"
mv "$out/$name.tar.gz.part" "$out/$name.tar.gz"
echo "$out/$name.tar.gz"
echo "$(ls "$out"/ccqd_client-*.whl)"
