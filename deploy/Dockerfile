# One image for every ParticleFormer service. CPU torch by default; the CUDA world model uses
# docker-compose.cuda.yml, which rebuilds with TORCH_INDEX pointing at a CUDA wheel index.
# Build arguments for a host without an image registry or the PyTorch index (deploy/compose-smoke.sh
# sets them there): BASE_IMAGE, a Debian bookworm image with Python 3.11 and pip (deploy/base-image.sh
# makes one with debootstrap), and TORCH_INDEX, any wheel index with torch and its dependencies (a
# local one: deploy/wheel-index.sh).
ARG BASE_IMAGE=python:3.11-slim-bookworm
FROM ${BASE_IMAGE}

ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu

ENV DEBIAN_FRONTEND=noninteractive PYTHONUNBUFFERED=1 MUJOCO_GL=egl PIP_NO_CACHE_DIR=1
RUN apt-get update \
 && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 libegl1 libegl-mesa0 libgl1 \
      libgl1-mesa-dri libgbm1 \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /app
# torch first, from the chosen index, so the package install cannot pull another build
RUN pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX}"
# then every other dependency at the exact version of the lock (scripts/lock.sh refreshes it), so two
# builds install the same versions; the package itself adds nothing to resolve
COPY deploy/requirements.lock ./
RUN pip install -r requirements.lock
COPY pyproject.toml README.md ./
COPY services ./services
RUN pip install --no-deps .
COPY models ./models

# every container runs one `pf` subcommand (see docker-compose.yml)
ENTRYPOINT []
CMD ["pf", "--help"]
