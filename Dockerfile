# syntax=docker/dockerfile:1
# exotune: the API and the clinician dashboard on one port, migrating its database before
# every start. compose.yaml runs it with PostgreSQL (README, "Deploy with docker compose").
# The install, prestart and start steps are the scripts in deploy/, which tests/deploy runs
# as they are in a clean virtual environment.

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# -- builder: exotune and every runtime dependency as wheels --------------------------------
FROM ${PYTHON_IMAGE} AS builder
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY core_fuzzy/ core_fuzzy/
COPY sim_device/ sim_device/
COPY server/ server/
COPY clinic_ui/ clinic_ui/
COPY deploy/build-wheels.sh deploy/
RUN sh deploy/build-wheels.sh /src /wheels

# -- runtime: the wheels installed offline, no source, no compiler, not root ----------------
FROM ${PYTHON_IMAGE} AS runtime
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONUNBUFFERED=1 \
    PATH=/opt/exotune/bin:$PATH \
    EXOTUNE_HOST=0.0.0.0 \
    EXOTUNE_PORT=8000 \
    EXOTUNE_DATA_DIR=/var/lib/exotune \
    EXOTUNE_DB_WAIT_TIMEOUT=60 \
    NUMBA_CACHE_DIR=/var/cache/exotune/numba \
    MPLCONFIGDIR=/var/cache/exotune/matplotlib
RUN groupadd --system --gid 10001 exotune \
    && useradd --system --uid 10001 --gid exotune --home-dir /var/lib/exotune \
        --no-create-home --shell /usr/sbin/nologin exotune \
    && install -d -o exotune -g exotune -m 0750 /var/lib/exotune /var/cache/exotune
COPY deploy/install.sh /opt/exotune-deploy/
# The wheels are mounted for this step only, so they never become a layer of the image.
RUN --mount=type=bind,from=builder,source=/wheels,target=/wheels \
    sh /opt/exotune-deploy/install.sh /wheels /opt/exotune
COPY deploy/prestart.sh deploy/start.sh deploy/healthcheck.py /opt/exotune-deploy/
# Numeric, so that a runtime can check it is not root without reading /etc/passwd.
USER 10001:10001
WORKDIR /var/lib/exotune
EXPOSE 8000
# Generous start period: the first start compiles the numba kernels.
HEALTHCHECK --interval=30s --timeout=5s --start-period=120s --retries=3 \
    CMD ["python", "/opt/exotune-deploy/healthcheck.py"]
CMD ["sh", "/opt/exotune-deploy/start.sh"]
