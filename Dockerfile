# The dbmc image for docker-compose.yml: this checkout, installed once at build.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY dbmc ./dbmc
COPY dbmc_io ./dbmc_io
COPY dbmc_cli ./dbmc_cli
COPY experiments ./experiments
COPY net ./net
COPY agent ./agent
COPY orchestrator ./orchestrator
COPY recorder ./recorder
COPY scenarios ./scenarios
RUN pip install --no-cache-dir --root-user-action=ignore .
# No usage data from rerun; no progress bars in container logs.
ENV CI=true RERUN_ANALYTICS=false
