# One image for every aerotwin service; compose.yaml picks the subcommand.
FROM python:3.11-slim-bookworm

# open3d needs libusb-1.0-0, libgomp1 and libgl1 at import time.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 libgl1 \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /app
# torch first: pass --build-arg TORCH_INDEX=<PyTorch's CPU wheel index> for the small CPU build;
# left empty, pip takes the default (CUDA) build of the same version.
ARG TORCH_INDEX=""
RUN pip install --no-cache-dir torch==2.13.0 ${TORCH_INDEX:+--index-url "$TORCH_INDEX"}
COPY pyproject.toml README.md ./
COPY bus_schema ./bus_schema
COPY services ./services
RUN pip install --no-cache-dir .

ENV PYTHONUNBUFFERED=1 \
    AEROTWIN_MODE=client \
    AEROTWIN_NO_MULTICAST_SCOUTING=true
ENTRYPOINT ["aerotwin"]
CMD ["--help"]
