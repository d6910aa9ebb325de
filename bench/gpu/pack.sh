#!/bin/sh
# Pack, here, the GPU binaries for the device call (issue 10): strip `reflex` (built with
# --features cuda), `kernel-selftest` and `kernel-bench` into ONE tar and compress it with xz and a
# dictionary larger than the tar, so the LLVM that all three link in is stored about once.
# Output: .gpu/bundle.tar.xz (+ .gpu/bundle.txt, a manifest) at the repository root; it travels
# with `carry: [".gpu", ".whl"]`, which must stay under 64 MiB. bench/gpu/run_all.sh unpacks it.
#
#   sh bench/gpu/pack.sh                 # binaries from /work/target-cuda/release
#   BIN_DIR=DIR sh bench/gpu/pack.sh     # elsewhere
#   XZ_OPTS='-T1 --lzma2=preset=9e,dict=512MiB' sh bench/gpu/pack.sh
#   DEST=.gpu-next sh bench/gpu/pack.sh  # a second bundle beside .gpu/ (/.gpu-next/ is git-
#                                        # ignored): a follow-up call on the warm machine carries it
#                                        # alone and runs run_all.sh with BUNDLE=.gpu-next/bundle.tar.xz
#
# Build first (see /work/shared/tools/GPU.md):
#   CUDARC_CUDA_VERSION=13000 CARGO_TARGET_DIR=/work/target-cuda cargo build --release \
#     -p reflex-cli -p reflex-kernels --features reflex-cli/cuda,reflex-kernels/cuda --bins
# Unpacking needs about dict-size of memory (512 MiB); the device has plenty.
set -eu
root=$(git -C "$(dirname "$0")" rev-parse --show-toplevel)
BIN_DIR=${BIN_DIR:-/work/target-cuda/release}
BINS=${BINS:-"reflex kernel-selftest kernel-bench"}
XZ_OPTS=${XZ_OPTS:-"-T1 --lzma2=preset=6,dict=512MiB"}
LIMIT=$((64 * 1024 * 1024))
DEST=${DEST:-.gpu}
dest="$root/$DEST"

git -C "$root" check-ignore -q "$DEST/bundle.tar.xz" || { echo "pack.sh: $DEST/ is not git-ignored (add it to .gitignore)" >&2; exit 1; }
missing=""
for b in $BINS; do
    [ -f "$BIN_DIR/$b" ] && [ -x "$BIN_DIR/$b" ] || missing="$missing $b"
done
if [ -n "$missing" ]; then
    echo "pack.sh: missing in $BIN_DIR:$missing" >&2
    echo "pack.sh: build them first (see the header of this script); nothing was written" >&2
    exit 1
fi

mkdir -p "$dest"
stage=$(mktemp -d "${TMPDIR:-/tmp}/reflex-pack.XXXXXX")
trap 'rm -rf "$stage"' EXIT INT TERM
mkdir "$stage/bin"
echo "stripping from $BIN_DIR:"
for b in $BINS; do
    strip -o "$stage/bin/$b" "$BIN_DIR/$b"
    chmod +x "$stage/bin/$b"
    printf '  %-16s %10s -> %10s bytes (built %s)\n' "$b" \
        "$(stat -c %s "$BIN_DIR/$b")" "$(stat -c %s "$stage/bin/$b")" \
        "$(date -u -r "$BIN_DIR/$b" +%Y-%m-%dT%H:%M:%SZ)"
done
# The manifest goes into the tar too, so the device can tell which build it unpacked.
{
    echo "packed_utc: $(date -u +%Y-%m-%dT%H:%M:%SZ)"
    echo "git_head: $(git -C "$root" rev-parse HEAD 2>/dev/null || echo unknown)"
    echo "git_dirty_files: $(git -C "$root" status --porcelain 2>/dev/null | wc -l)"
    echo "xz_opts: $XZ_OPTS"
    for b in $BINS; do
        echo "bin: $b $(stat -c %s "$stage/bin/$b") $(sha256sum "$stage/bin/$b" | cut -d' ' -f1) built $(date -u -r "$BIN_DIR/$b" +%Y-%m-%dT%H:%M:%SZ)"
    done
} > "$stage/bin/MANIFEST"
tar -C "$stage/bin" -cf "$stage/bundle.tar" MANIFEST $BINS
tar_bytes=$(stat -c %s "$stage/bundle.tar")
echo "tar: $tar_bytes bytes; xz $XZ_OPTS ..."
t0=$(date +%s)
# shellcheck disable=SC2086 # XZ_OPTS is a list of options
xz $XZ_OPTS -c "$stage/bundle.tar" > "$stage/bundle.tar.xz"
t1=$(date +%s)
xz -t "$stage/bundle.tar.xz"
mv -f "$stage/bundle.tar.xz" "$dest/bundle.tar.xz"
{
    cat "$stage/bin/MANIFEST"
    echo "tar_bytes: $tar_bytes"
    echo "xz_bytes: $(stat -c %s "$dest/bundle.tar.xz")"
    echo "xz_sha256: $(sha256sum "$dest/bundle.tar.xz" | cut -d' ' -f1)"
} > "$dest/bundle.txt"
xz_bytes=$(stat -c %s "$dest/bundle.tar.xz")
echo "bundle: $dest/bundle.tar.xz $xz_bytes bytes ($(awk "BEGIN{printf \"%.1f MiB, %.1f%% of the tar, %ds\", $xz_bytes/1048576, 100*$xz_bytes/$tar_bytes, $t1-$t0}"))"

# Everything in .gpu travels, so say what else is there.
others=$(find "$dest" -mindepth 1 -maxdepth 1 ! -name bundle.tar.xz ! -name bundle.txt | sed 's|.*/||' | tr '\n' ' ')
[ -z "$others" ] || echo "note: $DEST/ also holds (and carries): $others"
gpu_bytes=$(du -sb "$dest" | cut -f1)
whl_bytes=0
[ -d "$root/.whl" ] && whl_bytes=$(du -sb "$root/.whl" | cut -f1)
[ "$whl_bytes" -gt 0 ] || echo "warning: .whl/ is missing or empty: run sh bench/gpu/fetch_wheels.sh (the lerobot stage needs it)"
total=$((gpu_bytes + whl_bytes))
echo "carry [\"$DEST\", \".whl\"]: $DEST $gpu_bytes + .whl $whl_bytes = $total bytes ($(awk "BEGIN{printf \"%.2f\", $total/1048576}") MiB; limit 64 MiB)"
if [ "$total" -ge "$LIMIT" ]; then
    echo "pack.sh: the carry is over 64 MiB: try XZ_OPTS='-T1 --lzma2=preset=9e,dict=512MiB', or leave a binary out (BINS=...)" >&2
    exit 2
fi
