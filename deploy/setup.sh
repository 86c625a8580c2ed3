#!/usr/bin/env bash
# Installs every system package Revisit needs to build, run, train and test (Debian 12).
# Safe to run repeatedly. Runs apt-get as root (or through sudo when not root).
set -euo pipefail

PACKAGES=(
  build-essential cmake pkg-config git
  libboost-dev libboost-system-dev    # Boost.Asio: the server's and client's networking
  libssl-dev                          # OpenSSL: TLS; SHA-256 of the model, index and uploaded images
  libopencv-dev                       # OpenCV: image decoding (imgcodecs) and inference (dnn)
  libjpeg62-turbo-dev libwebp-dev     # the bounded image decoder: libjpeg decodes JPEGs itself (scan and
                                      # memory limits), libwebp reads WebP headers
  zlib1g-dev libpng-dev               # zlib: the decoder checks a PNG's image data length; tests write PNG
                                      # chunks (zlib) and interlaced PNGs (libpng)
  libxnnpack-dev libpthreadpool-dev   # XNNPACK: the fast inference engine (about 4.6x OpenCV dnn as revisitd runs it, docs/benchmarks.md)
  libflann-dev liblz4-dev             # FLANN randomized k-d forest (its headers need lz4)
  libsqlite3-dev sqlite3              # SQLite: the embedded map database
  libpq-dev postgresql-15             # PostgreSQL: the shared map database for replicas (libpq; the
                                      # server for deploy/pg.sh's private test cluster)
  nlohmann-json3-dev                  # JSON protocol headers, sidecars, CLI output
  libeigen3-dev                       # linear algebra used by the evaluator
  libcli11-dev                        # command-line and config-file parsing
  libtomlplusplus-dev                 # the auth file (TOML [[token]] tables)
  librosbag-dev libsensor-msgs-dev libnav-msgs-dev libgeometry-msgs-dev  # ROS 1 bags (librosbag) and their
                                      # message types, for `revisit upload --bag` and revisit-eval --reference-bag
  libfastcdr-dev libfastrtps-dev      # Fast-CDR: ROS 2 bag payloads; Fast DDS (ROS 2's default DDS): revisit-ros2
  fastddsgen default-jre-headless     # generates the ROS 2 message classes from ros2_msgs/idl (a Java program)
  libyaml-cpp-dev                     # a ROS 2 bag folder's metadata.yaml
  libspdlog-dev libfmt-dev            # logging and formatting
  libgtest-dev libbenchmark-dev       # tests and benchmarks
  libtorch-dev                        # trainer (LibTorch, CPU)
  libonnx-dev libprotobuf-dev protobuf-compiler  # reading ONNX models for XNNPACK; trainer's ONNX export
  gnuplot-nox                         # evaluator plots
  clang libclang-rt-14-dev            # the libFuzzer target with ASan/UBSan (fuzz/run.sh)
  python3-pytest python3-pip python3-venv python3-setuptools python3-wheel  # the Python client's install and tests
)

SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi

missing=()
for p in "${PACKAGES[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing ${missing[*]}" >&2
  $SUDO apt-get update
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y --no-install-recommends "${missing[@]}"
else
  echo "setup: all system packages present" >&2
fi
