# HE-LRR Studio: one image for the backend and the simulated controller (docker-compose.yml).

# The wheel, with the control loop's pure core compiled by mypyc (docs/realtime.md); built where
# gcc and the Python headers are, installed into the slim image below. The package's
# dependencies are installed here only for mypyc's type check.
FROM python:3.11 AS wheel
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY . .
RUN pip install "mypy~=1.17" "setuptools>=69" wheel . \
    && HELRR_COMPILE_CORE=1 pip wheel --no-build-isolation --no-deps --wheel-dir /wheels . \
    && python -m zipfile -l /wheels/*.whl | grep -q 'controller/kinematics\..*\.so'

FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    HELRR_DATA_DIR=/data

COPY --from=wheel /wheels /wheels
RUN pip install /wheels/*.whl \
    && rm -rf /wheels \
    && python -c "from controller import core; print(core.describe())" \
    && useradd --system --uid 10001 --home-dir /nonexistent --shell /usr/sbin/nologin helrr \
    && mkdir -p /data \
    && chown helrr /data \
    && chmod 0700 /data

# Not root: the process only needs its data directory (secret key, SQLite when no PostgreSQL).
USER helrr
WORKDIR /data
VOLUME ["/data"]
EXPOSE 8000

HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=5 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/v1/health', timeout=3)"]

CMD ["helrr", "serve", "--host", "0.0.0.0", "--port", "8000"]
