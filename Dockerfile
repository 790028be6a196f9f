# One image for every rlguard node. torch is pinned to 2.13.0; point pip at a CPU wheel index
# (build arg PIP_EXTRA_INDEX_URL) to avoid the multi-GB CUDA build.
FROM python:3.11-slim
ARG PIP_EXTRA_INDEX_URL=""
ENV PIP_EXTRA_INDEX_URL=${PIP_EXTRA_INDEX_URL} PYTHONUNBUFFERED=1
WORKDIR /app
COPY pyproject.toml README.md ./
COPY protocol protocol
COPY monitor monitor
COPY simulators simulators
COPY services services
RUN pip install --no-cache-dir "torch==2.13.0" && pip install --no-cache-dir .
# Never root: a node needs no privilege (ports above 1024, its secrets mounted read-only).
# docker-compose.yml runs it as the uid that owns ./secrets (RLGUARD_UID), else this one.
RUN useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin rlguard
USER 10001:10001
ENTRYPOINT ["rlguard"]
