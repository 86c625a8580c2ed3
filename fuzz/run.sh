#!/usr/bin/env bash
# Builds fuzz/request_fuzzer.cc with clang, libFuzzer, ASan and UBSan, and runs it.
#
# Usage: fuzz/run.sh SECONDS [WORK_DIR]
# The seed corpus (valid frames of the request types and synthetic JPEG/PNG/BMP/PNM/WebP/TIFF
# images, written by fuzz/make_corpus.cc on the first run) is WORK_DIR/corpus, which grows as
# the fuzzer finds new paths; crashes land in WORK_DIR as crash-*. Exits non-zero on a finding. Needs Debian's
# clang and libclang-rt-14-dev (deploy/setup.sh installs them).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
seconds="${1:?usage: $0 SECONDS [WORK_DIR]}"
work="${2:-$root/build/fuzz}"
command -v clang++ >/dev/null || { echo "fuzz: clang++ not found (apt-get install clang libclang-rt-14-dev)"; exit 77; }
mkdir -p "$work/corpus"
bin="$work/request_fuzzer"
# Include directories as the CMake build has them (cmake/RevisitHeaders.cmake): one link per folder
# these programs are made of, never the repository root.
for folder in common proto inference tests; do
  mkdir -p "$work/include/$folder"
  ln -sfn "$root/$folder" "$work/include/$folder/$folder"
done
flags=(-std=c++17 -O1 -g -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=undefined
       -I"$work/include/common" -I"$work/include/proto" -I"$work/include/inference")
sources=("$root/fuzz/request_fuzzer.cc" "$root/proto/frame.cc" "$root/proto/messages.cc" "$root/proto/requests.cc"
  "$root/inference/image_header.cc" "$root/inference/image_decoder.cc" "$root/common/status.cc")
if [ ! -x "$bin" ] || [ -n "$(find "${sources[@]}" "$root/proto"/*.h "$root/inference"/image_*.h -newer "$bin" 2>/dev/null)" ]; then
  echo "fuzz: building $bin" >&2
  clang++ "${flags[@]}" "${sources[@]}" $(pkg-config --cflags --libs libjpeg libwebp zlib opencv4) -o "$bin"
fi
if [ -z "$(ls -A "$work/corpus")" ]; then
  # Seeds: synthetic images and valid frames, made here (nothing is committed but the code).
  g++ -std=c++17 -O1 -I"$work/include/proto" -I"$work/include/tests" \
    "$root/fuzz/make_corpus.cc" "$root/proto/frame.cc" "$root/proto/messages.cc" \
    $(pkg-config --cflags --libs opencv4) -o "$work/make_corpus"
  "$work/make_corpus" "$work/corpus"
fi
cd "$work"
"$bin" -max_total_time="$seconds" -max_len=65536 -rss_limit_mb=2048 -print_final_stats=1 corpus
