#!/usr/bin/env bash
# Issue 28, faults on purpose: a full disk for the recorder and for the capture store. The main
# job (the demo, the default pipeline, at --rate 8) records onto a 1 MB filesystem and stores
# its captures on a 100 KB one (tmpfs; needs root to mount: run as root or under sudo).
# Checked:
#   1. the recording stops cleanly with a status problem ("the recording stopped: ... No space
#      left on device") and the pipeline goes on: the run is still segmented, docked and
#      loop-closed after it (the log), the daemon exits 1 at the end;
#   2. nothing already written is lost: the recording left behind replays up to its last
#      closed chunk;
#   3. the capture store full: captures go on without their image (counted, logged), no
#      half-written file is left (every file is <sha256>.jpg and hashes to its name).
# Usage: sudo scripts/faults/full-disk.sh   (needs target/debug/piggyback)
set -u
cd "$(dirname "$0")/../.."
ROOT=$PWD
BIN=${PIGGYBACK_BIN:-$ROOT/target/debug/piggyback}
if [ "$(id -u)" -ne 0 ]; then
    echo "full-disk: needs root to mount the small filesystems (run under sudo)" >&2
    exit 2
fi
WORK=$(mktemp -d)
cleanup() {
    umount "$WORK/out/recordings" "$WORK/out/captures" 2>/dev/null
    rm -rf "$WORK"
}
trap cleanup EXIT
[ -n "${KEEP_LOG:-}" ] && trap 'cp "$WORK/run.log" "$KEEP_LOG"; cleanup' EXIT
ln -s "$ROOT/models" "$WORK/models"
ln -s "$ROOT/data" "$WORK/data"
cp "$ROOT/config/default.toml" "$WORK/config.toml"
mkdir -p "$WORK/out/recordings" "$WORK/out/captures"
mount -t tmpfs -o size=1m tmpfs "$WORK/out/recordings"
mount -t tmpfs -o size=100k tmpfs "$WORK/out/captures"
(cd "$WORK" && "$BIN" run --config config.toml --rate 8 --no-fleet \
    --bus-prefix "fulldisk$$" >"$WORK/run.log" 2>&1)
rc=$?
fail=0
check() { # $1: what, $2...: the command that must succeed
    local what=$1
    shift
    if "$@"; then echo "ok: $what"; else echo "FAILED: $what"; fail=1; fi
}
log=$WORK/run.log
plain() { sed 's/\x1b\[[0-9;]*m//g' "$log"; }
check "the daemon exits 1 (a part failed), not killed or hung (exit $rc)" test "$rc" -eq 1
check "the recording stopped with its reason" \
    bash -c "$(declare -f plain); log=$log; plain | grep -q 'the recording stopped: .*No space left on device'"
after=$(plain | sed -n '/the recording stopped/,$p')
check "the run is still docked and loop-closed after the recording stopped" \
    bash -c "grep -q 'loop closure: ' <<<\"\$1\" && grep -q 'decision=\"closed\"' <<<\"\$1\"" _ "$after"
check "the capture store ran full and captures went on without their image" \
    bash -c "$(declare -f plain); log=$log; plain | grep -q 'capture image not stored'"
rec=$(ls "$WORK"/out/recordings/*.mcap | head -1)
"$BIN" replay "$rec" --out "$WORK/replay" --config "$WORK/config.toml" >"$WORK/replay.log" 2>&1
r=$?
check "what was recorded replays (exit $r, $(stat -c %s "$rec") bytes, $(grep -o '"poses": [0-9]*' "$WORK/replay/summary.json" 2>/dev/null | head -1 | tr -d '"'))" test "$r" -eq 0
bad=0
while IFS= read -r f; do
    name=$(basename "$f")
    if [[ ! $name =~ ^[0-9a-f]{64}\.jpg$ ]] || [ "$(sha256sum "$f" | cut -c1-64)" != "${name%.jpg}" ]; then
        echo "  a half-written or misnamed capture: $name"
        bad=1
    fi
done < <(find "$WORK/out/captures" -type f)
check "every stored capture is whole ($(find "$WORK/out/captures" -type f | wc -l) stored)" test "$bad" -eq 0
[ $fail -eq 0 ] && echo "full-disk: every check passed" || echo "full-disk: some checks failed"
exit $fail
