#!/usr/bin/env bash
# Run the cargo-fuzz targets of the upload decoders for a bounded time each (default 300 s).
# Usage: fuzz/run.sh [SECONDS] [TARGET...]      (targets: tiff_frames raw_frames)
# Needs cargo-fuzz (`cargo install cargo-fuzz`) and a C++ compiler; works on the stable toolchain through
# RUSTC_BOOTSTRAP=1 (cargo-fuzz needs nightly-only sanitizer flags).
set -euo pipefail
cd "$(dirname "$0")"
secs="${1:-300}"
shift || true
targets=("$@")
[ ${#targets[@]} -eq 0 ] && targets=(tiff_frames raw_frames)
mkdir -p corpus/tiff_frames corpus/raw_frames artifacts
# Seeds: small valid u16 TIFFs and raw bodies (make_seeds.py) and a profile's f32 PSF TIFF.
python3 make_seeds.py corpus
cp -n ../calib/demo/psf_focus_1.tif corpus/tiff_frames/f32_psf.tif
for t in "${targets[@]}"; do
    echo "== $t for ${secs} s"
    RUSTC_BOOTSTRAP=1 cargo fuzz run "$t" "corpus/$t" -- \
        -max_total_time="$secs" -max_len=65536 -rss_limit_mb=2048 -timeout=10 \
        -artifact_prefix="artifacts/$t-" -print_final_stats=1 2>&1 | tee "artifacts/$t.log" | \
        grep -E "^(#[0-9]+ +(INITED|DONE|pulse)|stat::|==[0-9]+==|SUMMARY|Done)" || true
done
