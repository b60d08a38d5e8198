# fmguard image: the service, plant, attacker and operator (ENTRYPOINT fmguard <command>).
# Build from the repository root:  docker build -f deploy/Dockerfile -t fmguard .
FROM python:3.11-slim

# CPU torch by default; pass a wheel index for GPU or CPU-only builds, e.g.
#   --build-arg TORCH_INDEX=<your torch wheel index>
ARG TORCH=torch==2.13.0
ARG TORCH_INDEX=
ENV PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1

RUN useradd --system --create-home --home-dir /var/lib/fmguard fmguard
WORKDIR /opt/fmguard
RUN if [ -n "$TORCH_INDEX" ]; then pip install --index-url "$TORCH_INDEX" "$TORCH"; \
    else pip install "$TORCH"; fi
COPY pyproject.toml README.md ./
COPY service ./service
COPY simulators ./simulators
COPY clients ./clients
RUN pip install .

USER fmguard
VOLUME /var/lib/fmguard
EXPOSE 8000
ENTRYPOINT ["fmguard"]
CMD ["serve", "-m", "client", "-e", "tcp/router-a:7447", "--db", "/var/lib/fmguard/fmguard.db", "--http-host", "0.0.0.0"]
