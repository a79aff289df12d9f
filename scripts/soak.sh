#!/usr/bin/env bash
# Soak run: replay a looped synthetic recording through the real pipeline at a fixed frame
# rate for a time box, and report the resident memory of each process at the start and at
# the end, frames processed and frames lost.
#
#   scripts/soak.sh [SECONDS=600] [FPS=200] [WIDTHxHEIGHT=320x240] [ROI=32]
#
# Needs `cargo build --release --workspace` first. Writes into a temporary folder (kept and
# printed at the end).
set -euo pipefail
DURATION=${1:-600}
FPS=${2:-200}
SIZE=${3:-320x240}
ROI=${4:-32}
W=${SIZE%x*}
H=${SIZE#*x}
ROOT=$(cd "$(dirname "$0")/.." && pwd)
BIN="$ROOT/target/release"
WORK=$(mktemp -d /tmp/microvision-soak.XXXXXX)
"$BIN/microvision" synth --out "$WORK/rec" --scenario sinusoid --width "$W" --height "$H" --cycles 8 --phases 16 >/dev/null 2>&1
"$BIN/microvision" run --replay "$WORK/rec/frames" --phases 16 --mask "$WORK/rec/mask.png" \
    --background "$WORK/rec/background.png" --roi-size "$ROI" --loop --fps "$FPS" --out "$WORK/out" \
    >"$WORK/launcher.log" 2>&1 &
LAUNCHER=$!

rss() { # pid -> VmRSS in kB
    awk '/^VmRSS/ {print $2}' "/proc/$1/status" 2>/dev/null || echo 0
}
kids() { # name -> pid of the launcher's child
    for p in $(cat /proc/$LAUNCHER/task/*/children 2>/dev/null); do
        if [ "$(cat /proc/$p/comm 2>/dev/null)" = "$1" ]; then echo "$p"; fi
    done
    return 0
}
rows() { [ -f "$WORK/out/rotation.csv" ] && echo $(( $(wc -l <"$WORK/out/rotation.csv") - 1 )) || echo 0; }

sleep 10 # past start-up and the first cycles
declare -A START PIDS
for n in mv-producer mv-estimator mv-sink; do PIDS[$n]=$(kids $n); START[$n]=$(rss "${PIDS[$n]}"); done
ROWS0=$(rows); T0=$(date +%s)
sleep $((DURATION > 10 ? DURATION - 10 : 1))
declare -A END
for n in mv-producer mv-estimator mv-sink; do END[$n]=$(rss "${PIDS[$n]}"); done
ROWS1=$(rows); T1=$(date +%s)
kill -INT "$LAUNCHER"
wait "$LAUNCHER" || true
ROWS=$(rows)
LOST=$(awk -F, 'NR > 1 && $9 == "dropped"' "$WORK/out/rotation.csv" | wc -l)
NOTOK=$(awk -F, 'NR > 1 && $9 != "ok"' "$WORK/out/rotation.csv" | wc -l)
EST=$(grep -o 'mv-estimator: [0-9]* frames' "$WORK/launcher.log" | grep -o '[0-9]*' || echo "?")
echo "soak: ${W}x${H}, ${ROI}-px ROIs, ${DURATION} s at ${FPS} frames/s requested, folder $WORK"
for n in mv-producer mv-estimator mv-sink; do
    echo "  $n RSS: start ${START[$n]} kB, end ${END[$n]} kB, growth $(( ${END[$n]} - ${START[$n]} )) kB"
done
echo "  frames measured by the estimator: $EST; rows in rotation.csv: $ROWS (measured rate $(( (ROWS1 - ROWS0) / (T1 - T0 > 0 ? T1 - T0 : 1) )) frames/s)"
echo "  frames lost in transport: $LOST; rows not ok: $NOTOK"
echo "  end state: $(grep -o '"end_state": *"[^"]*"' "$WORK/out/summary.json")"
echo "  launcher: $(grep -o "latency p50.*ms" "$WORK/launcher.log" | tail -1)"
