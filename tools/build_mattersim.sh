#!/usr/bin/env bash
# Build the real Matterport3D Simulator's Python module (MatterSimPython, imported as `MatterSim`) headless, with
# OSMesa, into qad's cache folder, for tools/mattersim_check.py to compare qad's own `MatterSim` package with it.
# It downloads nothing. The simulator's source comes from one of (first found wins):
#   $MATTERSIM_SRC      a source tree (a checkout or an unpacked snapshot of peteanderson80/Matterport3DSimulator)
#   $MATTERSIM_MIRROR   a bare git mirror of that repository (unpacked with `git archive`), or the same as $1
# Output: ${QAD_CACHE:-$HOME/.cache/qad}/mattersim/build/MatterSim.cpython-*.so (the source copy beside it, in src/).
# Debian packages it needs: cmake g++ make pkg-config libopencv-dev libjsoncpp-dev libepoxy-dev libglm-dev
# libosmesa6-dev python3-dev pybind11-dev python3-numpy. A rebuild with the same source reuses the build folder.
# Two one-line patches make the 2019 source build on Debian 12: the pybind11 submodule is absent from a snapshot, so
# Debian's is used (find_package in place of add_subdirectory), and OpenCV 4 renamed CV_LOAD_IMAGE_ANYDEPTH.
set -euo pipefail

MIRROR=${MATTERSIM_MIRROR:-${1:-}}
CACHE=${QAD_CACHE:-$HOME/.cache/qad}
ROOT=$CACHE/mattersim
SRC=$ROOT/src
BUILD=$ROOT/build
PY=${MATTERSIM_PYTHON:-/usr/bin/python3}

die() { echo "build_mattersim.sh: $*" >&2; exit 2; }

for pkg in cmake g++ make pkg-config libopencv-dev libjsoncpp-dev libepoxy-dev libglm-dev libosmesa6-dev \
           python3-dev pybind11-dev python3-numpy; do
  if command -v dpkg >/dev/null 2>&1 && ! dpkg -s "$pkg" >/dev/null 2>&1; then
    die "Debian package $pkg is not installed (apt-get install $pkg)"
  fi
done
[ -x "$PY" ] || die "no python at $PY (set MATTERSIM_PYTHON)"

mkdir -p "$ROOT"
NEW=$(mktemp -d "$ROOT/src.XXXXXX")
trap 'rm -rf "$NEW"' EXIT
if [ -n "${MATTERSIM_SRC:-}" ]; then
  [ -f "$MATTERSIM_SRC/src/lib/MatterSim.cpp" ] || die "MATTERSIM_SRC=$MATTERSIM_SRC has no src/lib/MatterSim.cpp"
  cp -a "$MATTERSIM_SRC/." "$NEW/"
  rm -rf "$NEW/.git"
elif [ -n "$MIRROR" ]; then
  git --git-dir="$MIRROR" rev-parse --verify -q HEAD >/dev/null || die "$MIRROR is not a git repository"
  git --git-dir="$MIRROR" archive HEAD | tar -x -C "$NEW"
  git --git-dir="$MIRROR" rev-parse HEAD >"$NEW/.source-commit"
else
  die "no source: set MATTERSIM_SRC (a source tree) or MATTERSIM_MIRROR / \$1 (a bare git mirror of" \
      "peteanderson80/Matterport3DSimulator)"
fi

# the two patches; each must apply exactly once, or the source is not the one this script knows
grep -q '^add_subdirectory(pybind11)' "$NEW/CMakeLists.txt" || die "CMakeLists.txt has no add_subdirectory(pybind11)"
sed -i 's/^add_subdirectory(pybind11)$/find_package(pybind11 CONFIG REQUIRED)/' "$NEW/CMakeLists.txt"
grep -q 'CV_LOAD_IMAGE_ANYDEPTH' "$NEW/src/lib/NavGraph.cpp" || die "NavGraph.cpp has no CV_LOAD_IMAGE_ANYDEPTH"
sed -i 's/CV_LOAD_IMAGE_ANYDEPTH/cv::IMREAD_ANYDEPTH/' "$NEW/src/lib/NavGraph.cpp"

# a changed source replaces the old copy and its build
if [ -d "$SRC" ] && diff -rq "$SRC" "$NEW" >/dev/null 2>&1; then
  rm -rf "$NEW"
else
  rm -rf "$SRC" "$BUILD"
  mv "$NEW" "$SRC"
fi
trap - EXIT

# CMakeLists.txt forgets PYTHON_EXECUTABLE and looks for `python` on PATH again (for NumPy's headers): give it $PY
SHIM=$ROOT/pyshim
mkdir -p "$SHIM"
ln -sf "$PY" "$SHIM/python"
mkdir -p "$BUILD"
cd "$BUILD"
PATH=$SHIM:$PATH cmake "$SRC" -DOSMESA_RENDERING=ON -DPYTHON_EXECUTABLE="$PY" -DCMAKE_BUILD_TYPE=Release \
  -Wno-dev >cmake.log 2>&1 || { tail -30 cmake.log >&2; die "cmake failed (log: $BUILD/cmake.log)"; }
PATH=$SHIM:$PATH make -j"${JOBS:-2}" MatterSimPython >make.log 2>&1 \
  || { grep -m20 -B2 -A5 'error' make.log >&2; die "make failed (log: $BUILD/make.log)"; }
SO=$(ls "$BUILD"/MatterSim*.so 2>/dev/null | head -1)
[ -n "$SO" ] || die "no MatterSim*.so in $BUILD"
PYTHONPATH=$BUILD "$PY" -c "import MatterSim; MatterSim.Simulator()" || die "$SO does not import"
echo "$SO"
