#!/usr/bin/env bash
# Build the tf2_msgs Python message package (TFMessage only, tools/tf2_msgs/) with the rosidl tool-chain wheels
# of requirements-dev.txt and install it into a venv. PyPI has no tf2_msgs wheel for Jazzy; this is how the
# nodes' /tf output works in a pip-installed environment. `make venv` runs it after the pip installs.
#
#   tools/build_tf2_msgs.sh [VENV]        (default: .venv)
#
# - Builds in a temporary directory (configure, build, install to a staging prefix), checks the staged package
#   (import + a CDR round trip through its type support), and only then copies it into the venv: shared
#   libraries first, the Python package last, renamed into place, so the venv never holds an importable tf2_msgs
#   whose libraries are missing.
# - Idempotent: when the venv already holds a tf2_msgs built from the same sources that passes the check, it
#   does nothing.
# - Fails loudly: the failing step is named, with the tail of its log; the build directory is kept for a look.
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
SRC="$HERE/tf2_msgs"
VENV_ARG="${1:-.venv}"
STEP="start"
WORK=""
T_START=$(date +%s)

say() { echo "build_tf2_msgs: $*"; }
fail() {
    local log="${1:-}"
    echo "build_tf2_msgs: FAILED at step '$STEP'" >&2
    if [[ -n "$log" && -f "$log" ]]; then
        echo "---- last lines of $log ----" >&2
        tail -n 40 "$log" >&2
        echo "----" >&2
    fi
    [[ -n "$WORK" ]] && echo "build_tf2_msgs: build directory kept: $WORK" >&2
    exit 1
}
run_step() {  # run_step NAME LOG CMD...: runs CMD with output to LOG, fails with the step name and the log tail
    STEP="$1"; local log="$2"; shift 2
    local t0; t0=$(date +%s)
    "$@" >"$log" 2>&1 || fail "$log"
    say "$STEP: ok ($(( $(date +%s) - t0 )) s)"
}

[[ -d "$VENV_ARG" ]] || { STEP="find venv"; echo "build_tf2_msgs: no venv at '$VENV_ARG'" >&2; fail; }
VENV="$(cd "$VENV_ARG" && pwd)"
PY="$VENV/bin/python"
[[ -x "$PY" ]] || { STEP="find venv"; echo "build_tf2_msgs: $PY is not an executable" >&2; fail; }
for tool in cmake cc c++; do
    command -v "$tool" >/dev/null || { STEP="find tools"; echo "build_tf2_msgs: '$tool' is not on PATH" >&2; fail; }
done

STEP="inspect venv"
SITE="$("$PY" -c 'import sysconfig; print(sysconfig.get_path("platlib"))')" || fail
GEOMETRY_MSGS_VERSION="$("$PY" -c 'from importlib.metadata import version; print(version("ros-geometry-msgs"))')" \
    || { echo "build_tf2_msgs: ros-geometry-msgs is not installed in $VENV (pip install -r requirements-dev.txt)" >&2; fail; }
# What the installed package was built from: these sources, this script, the Python and geometry_msgs it built
# against. A different fingerprint means a rebuild.
FINGERPRINT="$( (cat "$0" "$SRC/package.xml" "$SRC/CMakeLists.txt" "$SRC/msg/TFMessage.msg";
                 "$PY" -c 'import sys; print(sys.version)'; echo "$GEOMETRY_MSGS_VERSION") | sha256sum | cut -d' ' -f1)"
MARKER="$VENV/share/tf2_msgs/hi2gsloc_build_fingerprint"

# The check, on the staged prefix or the venv: import, build a message, CDR round trip (loads the type support
# libraries, as a publisher does).
CHECK_PY='
from geometry_msgs.msg import TransformStamped
from rclpy.serialization import deserialize_message, serialize_message
import tf2_msgs.msg
from tf2_msgs.msg import TFMessage

t = TransformStamped()
t.header.frame_id, t.child_frame_id = "map", "base_link"
t.transform.translation.x, t.transform.rotation.w = 1.5, 1.0
back = deserialize_message(serialize_message(TFMessage(transforms=[t])), TFMessage)
assert back.transforms[0].child_frame_id == "base_link" and back.transforms[0].transform.translation.x == 1.5
print("tf2_msgs", tf2_msgs.msg.__file__, "ok")
'

if [[ -f "$MARKER" && "$(cat "$MARKER")" == "$FINGERPRINT" ]] && "$PY" -c "$CHECK_PY" >/dev/null 2>&1; then
    say "tf2_msgs in $VENV is up to date"
    exit 0
fi

WORK="$(mktemp -d "${TMPDIR:-/tmp}/build_tf2_msgs.XXXXXX")"
STAGE="$WORK/prefix"
# The ament/rosidl CMake code runs `python3` helpers and looks up typesupports in AMENT_PREFIX_PATH: both must be
# the venv's.
export PATH="$VENV/bin:$PATH"
export AMENT_PREFIX_PATH="$VENV"
export CMAKE_PREFIX_PATH="$VENV"

say "building tf2_msgs (TFMessage) against $VENV in $WORK"
run_step "configure" "$WORK/configure.log" \
    cmake -S "$SRC" -B "$WORK/build" -DCMAKE_BUILD_TYPE=Release -DBUILD_TESTING=OFF \
    -DCMAKE_INSTALL_PREFIX="$STAGE" -DPython3_EXECUTABLE="$PY"
run_step "build" "$WORK/build.log" cmake --build "$WORK/build" -j "$(nproc)"
run_step "install to staging" "$WORK/install.log" cmake --install "$WORK/build"

STAGE_SITE="$STAGE/lib/python$("$PY" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')/site-packages"
STEP="check staged package"
[[ -f "$STAGE_SITE/tf2_msgs/msg/__init__.py" ]] || { echo "build_tf2_msgs: no Python package in $STAGE_SITE" >&2; fail; }
run_step "check staged package" "$WORK/check_staged.log" \
    env PYTHONPATH="$STAGE_SITE" LD_LIBRARY_PATH="$STAGE/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}" "$PY" -c "$CHECK_PY"

# ---- into the venv: libraries, headers and CMake/ament files first, each file copied then renamed into place;
# the Python package last, a complete copy renamed into place. (Explicit `|| return 1`: `set -e` does not apply
# inside a function whose status is tested.)
STEP="install into venv"
install_tree() {  # install_tree SRC_DIR DST_DIR [FIND_ARGS...]
    local src="$1" dst="$2"
    shift 2
    (cd "$src" && find . -type f "$@") | while read -r rel; do
        mkdir -p "$dst/$(dirname "$rel")" || exit 1
        cp -p "$src/$rel" "$dst/$rel.tmp.$$" || exit 1
        mv -f "$dst/$rel.tmp.$$" "$dst/$rel" || exit 1
    done || return 1
}
install_python_package() {  # site-packages/tf2_msgs and its egg-info, each swapped in by rename
    local entry name new old
    for entry in "$STAGE_SITE"/tf2_msgs*; do
        name="$(basename "$entry")"
        new="$SITE/.$name.new.$$"
        old="$SITE/.$name.old.$$"
        rm -rf "$new" "$old" || return 1
        cp -a "$entry" "$new" || return 1
        if [[ -e "$SITE/$name" ]]; then mv "$SITE/$name" "$old" || return 1; fi
        mv "$new" "$SITE/$name" || return 1
        rm -rf "$old" || return 1
    done
}
{ rm -f "$MARKER" \
    && install_tree "$STAGE/lib" "$VENV/lib" -not -path './python*' \
    && install_tree "$STAGE/include" "$VENV/include" \
    && install_tree "$STAGE/share" "$VENV/share" \
    && install_python_package; } >"$WORK/install_venv.log" 2>&1 || fail "$WORK/install_venv.log"
say "install into venv: ok"

run_step "check installed package" "$WORK/check_installed.log" "$PY" -c "$CHECK_PY"
echo "$FINGERPRINT" >"$MARKER"
rm -rf "$WORK"
WORK=""
say "tf2_msgs installed into $VENV in $(( $(date +%s) - T_START )) s"
