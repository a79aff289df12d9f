#!/usr/bin/env bash
# The whole `microvision run` (start-up included) beside OpenCV's findTransformECC
# (Euclidean, one thread), on the same synthetic TIFF stacks, in the same run, at 320x240
# (32-px ROIs) and 1534x1024 (64-px ROIs). Also the pipeline's throughput from a TIFF stack
# and its end-to-end latency.
#
#   scripts/bench_ecc.sh [RUNS=3] [THREADS=0] [LENGTH=1]
#
# LENGTH multiplies the recordings' cycles (16 at 320x240, 8 at 1534x1024: 256 and 128
# frames): the start-up (processes, plan, the static layer's learning) is paid once per
# run, so a longer recording shows what a frame costs in a run of a lab's length. ECC
# measures every frame of the same recording either way.
#
# Installs opencv-python-headless and numpy from PyPI into a venv of its own
# (target/ecc-venv) the first time. Builds the workspace in release mode.
set -euo pipefail
RUNS=${1:-3}
THREADS=${2:-0}
LENGTH=${3:-1}
ROOT=$(cd "$(dirname "$0")/.." && pwd)
VENV="$ROOT/target/ecc-venv"
export OPENCV_LOG_LEVEL=ERROR # its TIFF reader warns about every page's predictor tag
if [ ! -x "$VENV/bin/python" ] || ! "$VENV/bin/python" -c 'import cv2, numpy' 2>/dev/null; then
    python3 -m venv "$VENV"
    "$VENV/bin/pip" install --quiet --disable-pip-version-check opencv-python-headless numpy
fi
(cd "$ROOT" && cargo build --release --workspace --quiet)
BIN="$ROOT/target/release/microvision"
WORK=$(mktemp -d /tmp/microvision-ecc.XXXXXX)
echo "OpenCV $("$VENV/bin/python" -c 'import cv2; print(cv2.__version__)'), $(nproc) cores, --threads $THREADS, folder $WORK"
printf '%-10s %4s %6s | %12s %12s %10s %10s | %12s %10s | %8s\n' \
    size run frames "mv ms/frame" "mv frames/s" "lat p50" "lat p99" "ECC ms/frame" "ECC err" ratio
for spec in "320 240 32 16" "1534 1024 64 8"; do
    read -r W H ROI CYCLES <<<"$spec"
    CYCLES=$((CYCLES * LENGTH))
    REC="$WORK/rec_${W}x${H}"
    "$BIN" synth --out "$REC" --scenario sinusoid --width "$W" --height "$H" --cycles "$CYCLES" \
        --format tiff >/dev/null 2>&1
    for run in $(seq 1 "$RUNS"); do
        OUT="$WORK/out_${W}x${H}_$run"
        T0=$(date +%s.%N)
        "$BIN" run --replay "$REC/frames.tiff" --phases 16 --mask "$REC/mask.png" \
            --background "$REC/background.png" --roi-size "$ROI" --threads "$THREADS" \
            --out "$OUT" --force >"$OUT.log" 2>&1
        T1=$(date +%s.%N)
        FRAMES=$(($(wc -l <"$OUT/rotation.csv") - 1))
        OK=$(awk -F, 'NR > 1 && $9 == "ok"' "$OUT/rotation.csv" | wc -l)
        [ "$OK" -eq "$FRAMES" ] || echo "warning: $((FRAMES - OK)) of $FRAMES frames not ok in $OUT"
        LAT=$("$VENV/bin/python" -c 'import json,sys; l=json.load(open(sys.argv[1]))["timings"]["latency_ms"]; print("%.1f %.1f" % (l["p50"], l["p99"]))' "$OUT/summary.json")
        ECC=$("$VENV/bin/python" "$ROOT/scripts/ecc_peer.py" "$REC/frames.tiff" "$REC/mask.png" "$REC/truth.csv")
        "$VENV/bin/python" - "$W" "$H" "$run" "$FRAMES" "$T0" "$T1" "$LAT" "$ECC" <<'PY'
import json, sys
w, h, run, frames, t0, t1, lat, ecc = sys.argv[1:9]
frames = int(frames)
mv = (float(t1) - float(t0)) / frames
p50, p99 = lat.split()
e = json.loads(ecc)
ratio = mv / e["ecc_s_per_frame_median"]
print(f"{w + 'x' + h:<10} {run:>4} {frames:>6} | {mv * 1e3:>12.2f} {1 / mv:>12.0f} {p50:>10} {p99:>10} | "
      f"{e['ecc_s_per_frame_median'] * 1e3:>12.2f} {e['angle_err_max_mdeg']:>7.2f} md | {ratio:>8.3f}")
PY
    done
done
echo "ratio = whole microvision run per frame (start-up included) / ECC's median per frame; goal <= 0.05"
echo "ECC err = ECC's max |angle error| against truth.csv, millidegrees (microvision's: the run's own rows)"
