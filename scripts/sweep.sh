#!/usr/bin/env bash
# Robustness sweep on recordings no test was tuned on: synthetic scenarios with seeds the
# tests do not use, each through the whole `microvision run` (a TIFF stack, the mask and
# the single mirror exposure the generator writes), compared with the generator's truth.
#
#   scripts/sweep.sh [FOLDER]
#   SWEEP_NO_MASK=1 scripts/sweep.sh [FOLDER]   # the same cases without --mask (automatic mask)
#   SWEEP_EXTRA='--flat-field' scripts/sweep.sh [FOLDER]   # the same cases with more `run` flags
#
# One line per case: the statuses, the largest angle and translation error of the `ok`
# frames, how many `ok` frames are wrong (angle off by more than 5 mdeg or translation by
# more than 0.5 px), and how many errors lie within 2 of their own standard error (frames;
# and, for strobed runs, the cycles' p-p), with the mean p-p error (the bias).
# Needs python3 (standard library only). Builds the workspace in release mode.
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
WORK=${1:-$(mktemp -d /tmp/microvision-sweep.XXXXXX)}
mkdir -p "$WORK"
(cd "$ROOT" && cargo build --release --workspace --quiet)
BIN="$ROOT/target/release/microvision"
echo "folder $WORK"

evaluate() { # OUT REC
    python3 - "$1" "$2" <<'PY'
import csv, math, os, sys
out, rec = sys.argv[1:3]
rows = list(csv.DictReader(open(os.path.join(out, "rotation.csv"))))
truth = {int(r["frame"]): r for r in csv.DictReader(open(os.path.join(rec, "truth.csv")))}
status, worst, worst_t, wrong, within, n = {}, 0.0, 0.0, 0, 0, 0
for r in rows:
    status[r["status"]] = status.get(r["status"], 0) + 1
    f = int(r["frame"])
    if r["status"] != "ok" or f == 0:
        continue
    t = truth[f]
    e = (float(r["angle_deg"]) - float(t["angle_deg"])) * 1e3
    et = math.hypot(float(r["tx_px"]) - float(t["tx_px"]), float(r["ty_px"]) - float(t["ty_px"]))
    worst, worst_t = max(worst, abs(e)), max(worst_t, et)
    wrong += abs(e) > 5 or et > 0.5
    n += 1
    within += abs(e) <= 2e3 * float(r["angle_se_deg"])
line = f"{sum(status.values())} frames {status}, max error {worst:.3f} mdeg / {worst_t:.4f} px, wrong ok {wrong}, frames within 2 SE {within}/{n}"
th = os.path.join(rec, "truth_harmonics.csv")
hm = os.path.join(out, "harmonics.csv")
if os.path.exists(th) and os.path.exists(hm):
    tp = {(int(r["cycle"]), int(r["harmonic"])): float(r["pp_deg"]) for r in csv.DictReader(open(th))}
    errs, cov = [], 0
    for r in csv.DictReader(open(hm)):
        if r["harmonic"] != "1" or not r["pp_deg"]:
            continue
        d = (float(r["pp_deg"]) - tp[(int(r["cycle"]), 1)]) * 1e3
        errs.append(d)
        cov += abs(d) <= 2e3 * float(r["pp_se_deg"])
    if errs:
        line += f"; p-p error mean {sum(errs) / len(errs):+.3f}, worst {max(map(abs, errs)):.3f} mdeg, cycles within 2 SE {cov}/{len(errs)}"
print(line)
PY
}

case_() { # NAME PHASES ROI SYNTH-ARGS...
    local name=$1 phases=$2 roi=$3
    shift 3
    local rec="$WORK/rec_$name" out="$WORK/out_$name"
    "$BIN" synth --out "$rec" --format tiff "$@" >/dev/null 2>&1
    local mask=(--mask "$rec/mask.png")
    [ -n "${SWEEP_NO_MASK:-}" ] && mask=()
    "$BIN" run --replay "$rec/frames.tiff" --phases "$phases" "${mask[@]}" \
        --background "$rec/background.png" --roi-size "$roi" ${SWEEP_EXTRA:-} --out "$out" --force \
        >"$out.log" 2>&1 || true
    printf '%-28s %s\n' "$name" "$(evaluate "$out" "$rec")"
}

case_ wide-periodic-101 1 64 --scenario wide-periodic --seed 101
case_ wide-periodic-102-800 1 64 --scenario wide-periodic --seed 102 --width 800 --height 600
case_ wide-resonating-103 16 64 --scenario sinusoid --wide-plate --pp-deg 5 --seed 103 --cycles 3
case_ large-angles-104-800 1 64 --scenario large-angles --seed 104 --width 800 --height 600
case_ sinusoid-105-1024-2deg 16 64 --scenario sinusoid --seed 105 --pp-deg 2 --width 1024 --height 768
case_ sinusoid-106-8-phases 8 64 --scenario sinusoid --seed 106 --phases 8 --cycles 6
case_ sinusoid-107-12-phases 12 48 --scenario sinusoid --seed 107 --phases 12 --cycles 5 --width 800 --height 600
case_ sinusoid-111-5deg 16 64 --scenario sinusoid --seed 111 --pp-deg 5 --cycles 3
case_ calibration-109 1 64 --scenario calibration --seed 109
for seed in 7 20 21 22 23; do
    case_ "long-run-$seed-320" 16 32 --scenario long-run --seed "$seed" --width 320 --height 240 --cycles 20
done
# devices and optics unlike the generator's default (`synth --scene NAME=VALUE`):
# magnification (holes of 9 and 3.9 px), a blurrier objective (NA 0.25: PSF sigma 1.0 px),
# a substrate brighter than the plate, denser holes, the pivot inside the frame, a plate
# with almost no grain (only the holes to go by), more dust
case_ scene-mag-0.3 16 64 --scenario sinusoid --seed 201 --scene um_per_px=0.3
case_ scene-mag-0.7 16 64 --scenario sinusoid --seed 202 --scene um_per_px=0.7
case_ scene-na-0.25 16 64 --scenario sinusoid --seed 203 --scene numerical_aperture=0.25
case_ scene-bright-substrate 16 64 --scenario sinusoid --seed 204 --scene substrate_dn=700 --scene plate_dn=300
case_ scene-dense-holes 16 64 --scenario sinusoid --seed 206 --scene hole_pitch_um=4 --scene hole_side_um=2
case_ scene-pivot-inside 16 64 --scenario sinusoid --seed 207 --scene 'pivot_frac=[0.5,0.4]'
case_ scene-weak-grain 16 64 --scenario sinusoid --seed 208 --scene grain_rms=0.005
case_ scene-dusty 16 64 --scenario sinusoid --seed 209 --scene specks=20
case_ wide-scene-mag-0.7 1 64 --scenario wide-periodic --seed 212 --scene um_per_px=0.7
case_ wide-scene-mag-0.3 1 64 --scenario wide-periodic --seed 213 --scene um_per_px=0.3
case_ wide-scene-weak-grain 1 64 --scenario wide-periodic --seed 214 --scene grain_rms=0.005
case_ long-run-scene-mag-0.3 16 32 --scenario long-run --seed 218 --width 320 --height 240 --cycles 20 --scene um_per_px=0.3
# the camera and the substrate unlike the generator's default (`synth --camera NAME=VALUE`):
# low light (a quarter of the full well, 3 DN read noise), 3 % pixel gain (one mirror
# exposure, whose pattern the flat field then keeps by its gain share), heavy dust, a substrate texture of 10 % contrast, larger holes
# (more substrate in view), the pivot far outside the frame (nearly a translation), 8 phases
# at 5 deg p-p; a strobe whose pulse energy jitters (3 and 5 % rms) and drifts (-10 %)
case_ camera-low-light 16 64 --scenario sinusoid --seed 301 --camera full_well_e=2500 --camera read_noise_dn=3
case_ camera-prnu-3pc 16 64 --scenario sinusoid --seed 302 --camera prnu=0.03
case_ camera-dust-heavy 16 64 --scenario sinusoid --seed 303 --camera dust_spots=15 --camera 'dust_depth=[0.1,0.3]'
case_ camera-strobe 16 64 --scenario sinusoid --seed 312 --camera strobe_jitter=0.03 --camera strobe_drift=-0.1
case_ camera-strobe-wide 1 64 --scenario wide-periodic --seed 313 --camera strobe_jitter=0.05
case_ scene-strong-substrate 16 64 --scenario sinusoid --seed 304 --scene substrate_texture_rms=0.1
case_ scene-big-holes 16 64 --scenario sinusoid --seed 305 --scene hole_side_um=4
case_ scene-pivot-far 1 64 --scenario calibration --seed 306 --scene 'pivot_frac=[-1.5,0.4]'
case_ sinusoid-311-8-phases-5deg 8 64 --scenario sinusoid --seed 311 --phases 8 --pp-deg 5 --cycles 4
