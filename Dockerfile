# One Dockerfile, one image per service: --build-arg EXTRA=<sim|processor|trainer|recon|viewer|field|all> installs
# the base (contract, runtime, CLI, router, field adapters, recording) plus that service's extra, nothing more.
# compose.yaml builds each service's image with its own EXTRA and picks the subcommand.
FROM python:3.11-slim-bookworm

ARG EXTRA=all
# open3d (processor, recon) needs libusb-1.0-0, libgomp1 and libgl1 at import time; the others need no system package.
RUN case ",${EXTRA}," in *,processor,*|*,recon,*|*,all,*) \
      apt-get update \
      && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 libgl1 \
      && rm -rf /var/lib/apt/lists/* ;; esac

WORKDIR /app
# torch first, only where the extra needs it: pass --build-arg TORCH_INDEX=<PyTorch's CPU wheel index> for the
# small CPU build; left empty, pip takes the default (CUDA) build of the same version.
ARG TORCH_INDEX=""
RUN case ",${EXTRA}," in *,trainer,*|*,all,*) \
      pip install --no-cache-dir torch==2.13.0 ${TORCH_INDEX:+--index-url "$TORCH_INDEX"} ;; esac
COPY pyproject.toml README.md ./
COPY bus_schema ./bus_schema
COPY services ./services
RUN pip install --no-cache-dir ".[${EXTRA}]"

ENV PYTHONUNBUFFERED=1 \
    AEROTWIN_MODE=client \
    AEROTWIN_NO_MULTICAST_SCOUTING=true
ENTRYPOINT ["aerotwin"]
CMD ["--help"]
