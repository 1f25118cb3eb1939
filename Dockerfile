# One image for the Python services (api, worker, viewer); the command picks the role.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    OMP_NUM_THREADS=1 \
    OPENBLAS_NUM_THREADS=1 \
    MKL_NUM_THREADS=1 \
    ECPLAN_DATA_DIR=/data

WORKDIR /app
COPY pyproject.toml README.md ./
COPY service ./service
COPY worker ./worker
COPY web ./web
# gcc compiles the stage derivatives (solver.derivatives "compiled"; without it the engine
# evaluates the same functions in CasADi's virtual machine, bit-identical but slower), tcc
# builds interim ones in a fraction of a second for the stages that run while gcc works
RUN apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev tcc \
    && rm -rf /var/lib/apt/lists/*
RUN pip install . && useradd --create-home --uid 1000 ecplan && mkdir -p /data /cache \
    && chown ecplan /data /cache
USER ecplan
EXPOSE 8000 8080
CMD ["ecplan", "api", "--host", "0.0.0.0", "--port", "8000"]
