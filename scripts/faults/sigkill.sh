#!/usr/bin/env bash
# Issue 28, faults on purpose: the daemon SIGKILLed at N random moments of the main job
# (the demo, default pipeline: the odometry as a process, loop closure, captures and mapping
# as threads, recorder on), each kill followed by the checks:
#   1. the recording left behind reads up to its last closed chunk: `piggyback replay` of it
#      exits 0 (or 4 when the kill came before a run started: no IMU yet, or no pose) and
#      finds no damaged chunk in it;
#   2. nothing half-written among the captures: every file under captures/ is <sha256>.jpg and
#      hashes to its name (the trigger writes a temporary file, fsyncs and renames);
#   3. the next start is clean: the same command on the same bus prefix starts, plays and
#      exits 0 when stopped by SIGTERM (the dead processes' shared memory is cleaned up).
# Usage: scripts/faults/sigkill.sh [N] [RATE]   (defaults 50, 4: the 3-minute demo in 45 s)
# Needs target/debug/piggyback (cargo build -p piggyback). Prints one line per kill and a
# summary; exits 1 when any check failed.
set -u
cd "$(dirname "$0")/../.."
ROOT=$PWD
BIN=${PIGGYBACK_BIN:-$ROOT/target/debug/piggyback}
N=${1:-50}
RATE=${2:-4}
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
ln -s "$ROOT/models" "$WORK/models"
ln -s "$ROOT/data" "$WORK/data"
cp "$ROOT/config/default.toml" "$WORK/config.toml"
PREFIX="sigkill$$"
fail=0
# the moments, seeded so that a run can be repeated: uniform over the sped-up demo
mapfile -t MOMENTS < <(python3 -c "
import random; r = random.Random(28)
print('\n'.join(f'{r.uniform(0.3, 180.0 / $RATE):.2f}' for _ in range($N)))")

start() { # $1: log file; runs the daemon in its own process group, its pid in PID
    (cd "$WORK" && exec setsid "$BIN" run --config config.toml --rate "$RATE" --no-fleet \
        --bus-prefix "$PREFIX" >"$1" 2>&1) &
    PID=$!
}

for i in $(seq 0 $((N - 1))); do
    at=${MOMENTS[$i]}
    rm -rf "$WORK/out"
    start "$WORK/kill.log"
    sleep "$at"
    kill -KILL -- "-$PID" 2>/dev/null
    wait "$PID" 2>/dev/null
    problems=()
    seen="no recording"
    # 1. the recording
    rec=$(ls "$WORK"/out/recordings/*.mcap 2>/dev/null | head -1)
    if [ -n "$rec" ]; then
        seen="recording $(stat -c %s "$rec") B"
        "$BIN" replay "$rec" --out "$WORK/replay" --config "$WORK/config.toml" \
            >"$WORK/replay.log" 2>&1
        rc=$?
        seen="$seen, replay exit $rc, $(grep -o '"poses": [0-9]*' "$WORK/replay/summary.json" 2>/dev/null | head -1 | tr -d '"')"
        if [ $rc -ne 0 ] && [ $rc -ne 4 ]; then problems+=("replay of the recording exit $rc"); fi
        # exit 4 is right for a recording killed before its first run: no IMU yet, or no run
        if [ $rc -eq 4 ] && ! grep -qE "no IMU samples|published no pose" "$WORK/replay.log"; then
            problems+=("replay refused the recording: $(grep -m1 -i error "$WORK/replay.log")")
        fi
        if grep -q "damaged chunk" "$WORK/replay.log"; then
            problems+=("a damaged chunk in a killed recording")
        fi
        rm -rf "$WORK/replay"
    fi
    # 2. the captures
    seen="$seen, $(find "$WORK/out/captures" -type f 2>/dev/null | wc -l) captures"
    if [ -d "$WORK/out/captures" ]; then
        while IFS= read -r f; do
            name=$(basename "$f")
            if [[ ! $name =~ ^[0-9a-f]{64}\.jpg$ ]]; then
                problems+=("a capture file that is not <sha256>.jpg: $name")
            elif [ "$(sha256sum "$f" | cut -c1-64)" != "${name%.jpg}" ]; then
                problems+=("a capture whose bytes are not its name: $name")
            fi
        done < <(find "$WORK/out/captures" -type f)
    fi
    # 3. the next start
    rm -rf "$WORK/out"
    start "$WORK/next.log"
    sleep 4
    kill -TERM -- "-$PID" 2>/dev/null
    wait "$PID"
    rc=$?
    if [ $rc -ne 0 ]; then problems+=("the next start exit $rc: $(grep -m1 -E 'ERROR|error' "$WORK/next.log")"); fi
    if [ ${#problems[@]} -eq 0 ]; then
        echo "kill $((i + 1))/$N at ${at}s: ok ($seen)"
    else
        fail=$((fail + 1))
        echo "kill $((i + 1))/$N at ${at}s: FAILED: ${problems[*]}"
    fi
done
echo "sigkill: $((N - fail)) of $N kills passed every check"
[ $fail -eq 0 ]
