#!/usr/bin/env bash
# One command from a fresh clone to a working checkout:
#   .venv with the project (editable), torch==2.13.0 (CPU), DVC and the dev tools;
#   Debian's genuine ROS1 rosbag for the system python (interop tests, benchmark peer).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3.11}
command -v "$PYTHON" >/dev/null || PYTHON=python3

if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
  if ! /usr/bin/python3 -c 'import rosbag, sensor_msgs.point_cloud2' 2>/dev/null; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
      python3-rosbag python3-sensor-msgs python3-geometry-msgs python3-numpy >/dev/null
  fi
else
  echo "setup: not root, skipping the Debian ROS1 packages (interop tests will be skipped)" >&2
fi

"$PYTHON" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
"$VENV/bin/python" -m pip install -q "torch==2.13.0"
"$VENV/bin/python" -m pip install -q -e ".[dev]"
echo "setup: ready. Activate with: source $VENV/bin/activate"
