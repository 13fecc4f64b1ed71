# liverreg on Debian's dolfinx. Build from the repository root:
#   docker build -f docker/Dockerfile -t liverreg .                      (bookworm, dolfinx 0.5)
#   docker build -f docker/Dockerfile --build-arg RELEASE=trixie -t liverreg:trixie .  (0.9)
#   docker run --rm -v "$PWD/output:/work/liverreg/output" liverreg      (runs make demo)
ARG RELEASE=bookworm
FROM debian:${RELEASE}

ENV DEBIAN_FRONTEND=noninteractive
WORKDIR /work/liverreg

# Debian packages first, in their own layer: they change far less often than the code.
COPY docker/packages.txt docker/
COPY tools/install-packages.sh tools/
RUN tools/install-packages.sh docker/packages.txt && rm -rf /var/lib/apt/lists/*

COPY . .
# A venv or output copied from the build context would not belong to this image.
RUN rm -rf .venv .venv-* output && make venv

CMD ["make", "demo"]
