# One Dockerfile, one image per service (compose.yaml, generated from services/stack.py, builds each):
#   --build-arg EXTRA=<sim|processor|trainer|recon|viewer|field|all>  the base install plus that service's extra
#   --target router                                                     the base install, ENTRYPOINT `aerotwin router`
#                                                                        (the offline stand-in for eclipse/zenoh)
# Layers, most shared first: the base install's dependencies (the same layer in every image), the extra's system
# libraries and dependencies, then the source (a code change rebuilds only that last layer). The dependency
# layers are keyed on the requirement lists drawn from pyproject.toml, not on the file: an edit that leaves a
# list as it was (another extra's pins, the version, tool settings) rebuilds none of them.
#
# BASE: the official image by default; a machine without a registry builds one from Debian's archive
# (.ci/compose/check.py: mmdebstrap, Debian's python3 3.11). PIP_FIND_LINKS / PIP_EXTRA_INDEX_URL: hand pip local
# wheel folders or indexes (pip reads them from the environment). TORCH_INDEX: where the trainer's torch comes from:
# PyTorch's CPU wheels, not PyPI's default build with several GB of CUDA libraries; '' = only the indexes above
# (a wheel folder holding torch's CPU build).
ARG BASE=python:3.11-slim-bookworm

FROM ${BASE} AS requirements
COPY pyproject.toml .ci/compose/requirements.py /src/
RUN python3 /src/requirements.py /src/pyproject.toml > /src/base.txt \
    && for e in sim processor trainer recon viewer field all; do \
         python3 /src/requirements.py /src/pyproject.toml "$e" > "/src/$e.txt"; done

FROM ${BASE} AS deps
ARG PIP_FIND_LINKS=""
ARG PIP_EXTRA_INDEX_URL=""
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1
WORKDIR /app
COPY --from=requirements /src/base.txt /tmp/requirements/base.txt
RUN python3 -m pip install -r /tmp/requirements/base.txt "setuptools>=68"

# The base install as `aerotwin router`: what the offline compose stack runs in place of eclipse/zenoh.
FROM deps AS router
COPY pyproject.toml README.md ./
COPY bus_schema ./bus_schema
COPY services ./services
RUN python3 -m pip install --no-deps --no-build-isolation . && rm -rf build *.egg-info
ENV AEROTWIN_MODE=router \
    AEROTWIN_NO_MULTICAST_SCOUTING=true \
    AEROTWIN_STRICT_ENV=true
ENTRYPOINT ["aerotwin", "router"]
CMD ["--listen", "tcp/0.0.0.0:7447"]

FROM deps AS service
ARG EXTRA=all
# open3d (processor, recon) needs libusb-1.0-0, libgomp1, libgl1 and libegl1 at import time (without libegl1 recon
# died on its first tile: libEGL.so.1); the others need no system package.
RUN case ",${EXTRA}," in *,processor,*|*,recon,*|*,all,*) \
      apt-get update \
      && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 libgl1 libegl1 \
      && rm -rf /var/lib/apt/lists/* ;; esac
# a build argument is scoped to its stage: pip's local wheels and indexes again, for the extra's dependencies
ARG PIP_FIND_LINKS=""
ARG PIP_EXTRA_INDEX_URL=""
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
COPY --from=requirements /src/${EXTRA}.txt /tmp/requirements/extra.txt
RUN if grep -q '^torch==' /tmp/requirements/extra.txt && [ -n "${TORCH_INDEX}" ]; then \
      set -- --extra-index-url "${TORCH_INDEX}"; fi \
    && python3 -m pip install -r /tmp/requirements/extra.txt "$@"
COPY pyproject.toml README.md ./
COPY bus_schema ./bus_schema
COPY services ./services
RUN python3 -m pip install --no-deps --no-build-isolation . && rm -rf build *.egg-info

# Every service is a client of the stack's router, by explicit endpoint (multicast does not cross container
# networks); AEROTWIN_STRICT_ENV: an AEROTWIN_* variable that is no option of the service stops it in one line.
ENV AEROTWIN_MODE=client \
    AEROTWIN_NO_MULTICAST_SCOUTING=true \
    AEROTWIN_STRICT_ENV=true
ENTRYPOINT ["aerotwin"]
CMD ["--help"]
