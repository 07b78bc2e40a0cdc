# Sourced by the scripts: a Python virtual environment at clients/python/.venv with the Python
# client installed (editable) with its Meta-World, RealSense and test extras; prints the exact install
# command when python3 or its venv module is missing. Sets PY to the venv's python.
python_env() {
  local venv=clients/python/.venv
  if ! command -v python3 >/dev/null 2>&1; then
    echo "the Python client needs python3 (3.10 or newer): sudo apt-get install -y python3 python3-venv" >&2
    exit 1
  fi
  if [ ! -x "$venv/bin/python" ]; then
    if ! python3 -m venv "$venv" >/dev/null 2>&1; then
      rm -rf "$venv"
      echo "python3 cannot make a virtual environment: sudo apt-get install -y python3-venv" >&2
      exit 1
    fi
  fi
  PY="$venv/bin/python"
  # librealsense (pyrealsense2's wheel) needs libusb at import, even for recordings.
  if ! ls /usr/lib/*/libusb-1.0.so.0 >/dev/null 2>&1; then
    local sudo=""
    [ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null 2>&1 && sudo="sudo -n"
    echo "installing libusb for pyrealsense2 (apt-get install libusb-1.0-0)"
    $sudo apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 \
      || echo "could not install it: the RealSense tests will fail (sudo apt-get install libusb-1.0-0)"
  fi
  if ! "$PY" -c "import matching_client, metaworld, pytest, mypy, pyrealsense2, cv2, foxglove_schemas_protobuf" >/dev/null 2>&1; then
    echo "installing the Python client with Meta-World and RealSense into $venv (pip install -e 'clients/python[metaworld,realsense,test]')"
    local log="$venv/pip-install.log"
    if ! { "$PY" -m pip install --upgrade pip && "$PY" -m pip install -e 'clients/python[metaworld,realsense,test]'; } >"$log" 2>&1; then
      tail -30 "$log" >&2
      echo "pip install failed (full log: $log)" >&2
      exit 1
    fi
  fi
  # MuJoCo renders headless through EGL (Mesa).
  if ! ls /usr/lib/*/libEGL.so.1 /usr/lib/*/dri/swrast_dri.so >/dev/null 2>&1; then
    local sudo=""
    [ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null 2>&1 && sudo="sudo -n"
    echo "installing EGL and Mesa for headless MuJoCo rendering (apt-get install libegl1 libgl1-mesa-dri)"
    $sudo apt-get install -y -q libegl1 libgl1-mesa-dri >/dev/null 2>&1 \
      || echo "could not install them: the Meta-World tests will fail (sudo apt-get install libegl1 libgl1-mesa-dri)"
  fi
  export MUJOCO_GL=egl
}
