# The prediction service: onnxruntime on CPU, the bundled trained model, no torch.
#   docker build -t macformer .
#   docker run -p 8000:8000 -e MACFORMER_TOKEN=change-me macformer
# Settings are MACFORMER_* environment variables (docs/server.md), e.g. -e MACFORMER_PORT=9000.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MACFORMER_HOST=0.0.0.0 MACFORMER_PORT=8000
WORKDIR /src
# Dependencies first, pinned: this layer is rebuilt only when requirements/serve.txt changes.
COPY requirements/serve.txt requirements/serve.txt
RUN pip install --no-cache-dir -r requirements/serve.txt
# The package's code and the ONNX model only (.dockerignore keeps checkpoints, results, tests and docs out).
COPY pyproject.toml README.md ./
COPY macformer macformer
COPY runtime runtime
COPY model model
COPY export export
COPY server server
COPY benchmarks benchmarks
COPY sim sim
RUN pip install --no-cache-dir --no-deps . && pip check && rm -rf /src

RUN useradd --create-home --uid 10001 macformer
USER macformer
WORKDIR /home/macformer

EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=3s --start-period=20s --retries=3 \
    CMD python -c "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:${MACFORMER_PORT:-8000}/v2/health/ready', timeout=2).status != 200)"
CMD ["macformer", "serve"]
