#!/bin/sh
# pip-layer REQUIREMENTS [PIP ARGS]: install one dependency layer of an aerotwin image (the Dockerfile's deps-*).
# A wheel folder mounted at /wheels (`podman build -v DIR:/wheels:ro`; .ci/compose/check.py makes it on the host
# from the very wheels CI installed) is used alone: no index, nothing downloaded in the build. Without one, pip
# asks PyPI, and the trainer's torch comes from TORCH_INDEX (PyTorch's CPU wheels, not PyPI's CUDA build).
set -eu
req="$1"
shift
if ls /wheels/*.whl >/dev/null 2>&1; then
    exec python3 -m pip install --no-index --find-links /wheels -r "$req" "$@"
fi
if grep -q '^torch==' "$req" && [ -n "${TORCH_INDEX:-}" ]; then
    set -- --extra-index-url "$TORCH_INDEX" "$@"
fi
exec python3 -m pip install -r "$req" "$@"
