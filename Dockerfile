# One Dockerfile, one image per service (compose.yaml, generated from services/stack.py, builds each):
#   --build-arg EXTRA=<sim|processor|trainer|recon|viewer|field|all>  the base install plus that service's extra
#   --target router                                                     the base install, ENTRYPOINT `aerotwin router`
#                                                                        (the offline stand-in for eclipse/zenoh)
# Dependency layers form a tree (.ci/compose/requirements.py, LAYERS), so images share what they have in common:
#   deps (the base install: every image) -> science (scipy, numba) -> sim -> trainer -> all
#                                                                   -> open3d -> processor | recon
#                                                                   -> field
#        -> viewer
# a service's image is its extra's stage deps-EXTRA and the source on top (a code change rebuilds only that last
# layer). The layers are keyed on the requirement lists drawn from pyproject.toml, not on the file: an edit that
# leaves a list as it was (the version, tool settings, another layer's pins) rebuilds none of them.
#
# BASE: the official image by default; a machine without a registry builds one from Debian's archive
# (.ci/compose/check.py: mmdebstrap, Debian's python3 3.11). A wheel folder mounted at /wheels (podman build -v
# DIR:/wheels:ro) is all pip uses (.ci/compose/pip_layer.sh); without one it asks PyPI. TORCH_INDEX: where the
# trainer's torch comes from then: PyTorch's CPU wheels, not PyPI's default build with several GB of CUDA libraries.
ARG BASE=python:3.11-slim-bookworm
ARG EXTRA=all

FROM ${BASE} AS requirements
COPY pyproject.toml .ci/compose/requirements.py /src/
RUN python3 /src/requirements.py /src/pyproject.toml --layers /src/layers

FROM ${BASE} AS deps
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1
WORKDIR /app
COPY .ci/compose/pip_layer.sh /usr/local/bin/pip-layer
COPY --from=requirements /src/layers/base.txt /tmp/requirements/
RUN pip-layer /tmp/requirements/base.txt "setuptools>=68"

FROM deps AS deps-science
COPY --from=requirements /src/layers/science.txt /tmp/requirements/
RUN pip-layer /tmp/requirements/science.txt

FROM deps-science AS deps-sim
COPY --from=requirements /src/layers/sim.txt /tmp/requirements/
RUN pip-layer /tmp/requirements/sim.txt

FROM deps-sim AS deps-trainer
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
COPY --from=requirements /src/layers/trainer.txt /tmp/requirements/
RUN pip-layer /tmp/requirements/trainer.txt

# open3d needs libusb-1.0-0, libgomp1, libgl1 and libegl1 at import time (without libegl1 recon died on its first
# tile: libEGL.so.1); no other layer needs a system package.
FROM deps-science AS deps-open3d
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 libgl1 libegl1 \
    && rm -rf /var/lib/apt/lists/*
COPY --from=requirements /src/layers/open3d.txt /tmp/requirements/
RUN pip-layer /tmp/requirements/open3d.txt

FROM deps-open3d AS deps-processor
COPY --from=requirements /src/layers/processor.txt /tmp/requirements/
RUN pip-layer /tmp/requirements/processor.txt

FROM deps-open3d AS deps-recon
COPY --from=requirements /src/layers/recon.txt /tmp/requirements/
RUN pip-layer /tmp/requirements/recon.txt

FROM deps-science AS deps-field
COPY --from=requirements /src/layers/field.txt /tmp/requirements/
RUN pip-layer /tmp/requirements/field.txt

FROM deps AS deps-viewer
COPY --from=requirements /src/layers/viewer.txt /tmp/requirements/
RUN pip-layer /tmp/requirements/viewer.txt

FROM deps-trainer AS deps-all
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 libgl1 libegl1 \
    && rm -rf /var/lib/apt/lists/*
COPY --from=requirements /src/layers/all.txt /tmp/requirements/
RUN pip-layer /tmp/requirements/all.txt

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

FROM deps-${EXTRA} AS service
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
