# Sideview service image. The commands are the Makefile's (a test checks they agree).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 NUMBA_CACHE_DIR=/app/.numba-cache \
    MALLOC_ARENA_MAX=2

WORKDIR /app
COPY pyproject.toml README.md ./
COPY pipeline ./pipeline
COPY service ./service
RUN python -m pip install --upgrade pip && python -m pip install .
# MALLOC_ARENA_MAX: bounded glibc arenas keep RSS flat under many worker threads (bench/load.py).
# Compile the numba kernels at build time (~15 s) so that containers start warm.
RUN python -c "from service.warmup import warm_up; warm_up()" && chmod -R a+rX /app/.numba-cache

RUN useradd --create-home --uid 10001 sideview
USER sideview

EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=3s --start-period=20s --retries=3 \
  CMD python -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2).status == 200 else 1)"

# api: the same server as `make serve`; the worker service overrides this with `python -m service.worker`.
CMD ["python", "-m", "uvicorn", "service.app:app", "--host", "0.0.0.0", "--port", "8000"]
