#!/usr/bin/env bash
# CPU-only source build of MinkowskiEngine 0.5.4 into its own virtual environment.
#
# MinkowskiEngine ships no wheels and its build needs setuptools<60 and numpy<2, which the lidarseg
# environment cannot have (it needs numpy 2), so it is built and used in a separate venv that gets
# the same torch plus lidarseg and this adapter installed editable.
#
#   bash plugins/lidarseg-minkowski/build.sh                # -> /tmp/me-venv
#   ME_VENV=/opt/me bash plugins/lidarseg-minkowski/build.sh
#   bash plugins/lidarseg-minkowski/build.sh --patch-only   # re-apply the Python 3.10+ import patch
#                                                           # to an existing venv (no rebuild)
#
# Takes about 7 minutes on 2 cores. Needs root (or libopenblas-dev already installed) and the
# package registries.
set -euo pipefail
HERE="$(cd "$(dirname "$0")" && pwd)"
ROOT="$(cd "$HERE/../.." && pwd)"
VENV="${ME_VENV:-/tmp/me-venv}"
TORCH_VERSION="${TORCH_VERSION:-2.13.0}"
ME_VERSION="0.5.4"
JOBS="${MAX_JOBS:-2}"

# Python >= 3.10 removed the collections ABC aliases; MinkowskiEngine 0.5.4 imports `Sequence` from
# `collections` in several modules, subpackages included (utils/quantization.py), at build time and
# at import time. Rewrite every such import in the whole package tree, then fail if one is left.
patch_collections() {
  local pkg="$1"
  find "$pkg" -name '*.py' -exec sed -i \
    -e 's/^from collections import Sequence, namedtuple$/from collections import namedtuple\nfrom collections.abc import Sequence/' \
    -e 's/^from collections import Sequence$/from collections.abc import Sequence/' {} +
  if grep -rnE '^\s*from collections import .*\b(Sequence|Mapping|MutableMapping|Iterable|Callable)\b' \
       --include='*.py' "$pkg"; then
    echo "build.sh: collections ABC imports left unpatched in $pkg (above)" >&2
    exit 1
  fi
}

# A plain `import MinkowskiEngine` must work in the venv (no shim in the adapter), and the adapter
# must report itself available: fail the script otherwise.
smoke_test() {
  "$VENV/bin/python" -c "import MinkowskiEngine as ME; print('MinkowskiEngine', ME.__version__)"
  "$VENV/bin/python" -c "
import lidarseg_minkowski as m
caps = m.backend.capabilities()
print(caps)
assert caps.available, caps.reason"
}

if [[ "${1:-}" == "--patch-only" ]]; then
  PKG="$("$VENV/bin/python" -c 'import importlib.util as u; print(u.find_spec("MinkowskiEngine").submodule_search_locations[0])')"
  patch_collections "$PKG"
  find "$PKG" -name '__pycache__' -type d -prune -exec rm -rf {} +
  smoke_test
  echo "MinkowskiEngine in $VENV patched"
  exit 0
fi

WORK="$(mktemp -d /tmp/me-build.XXXXXX)"

if ! dpkg -s libopenblas-dev >/dev/null 2>&1; then
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libopenblas-dev
fi

python3 -m venv "$VENV"
# shellcheck disable=SC1091
. "$VENV/bin/activate"
pip install -q "torch==${TORCH_VERSION}"
pip install -q "setuptools<60" "numpy<2" wheel ninja

pip download -q --no-deps --no-binary :all: "MinkowskiEngine==${ME_VERSION}" -d "$WORK"
tar -xzf "$WORK"/MinkowskiEngine-${ME_VERSION}.tar.gz -C "$WORK"
SRC="$WORK/MinkowskiEngine-${ME_VERSION}"

# torch >= 2.1 headers need C++17; MinkowskiEngine 0.5.4 asks for C++14.
sed -i 's/-std=c++14/-std=c++17/g' "$SRC/setup.py"
patch_collections "$SRC/MinkowskiEngine"

cd "$SRC"
MAX_JOBS="$JOBS" python setup.py -q bdist_wheel --cpu_only --blas=openblas
pip install -q --no-deps dist/*.whl
pip install -q --no-deps -e "$ROOT" -e "$HERE"
pip install -q typer rich pydantic platformdirs h5py pytest hypothesis pillow
smoke_test
echo "MinkowskiEngine ${ME_VERSION} built into $VENV"
